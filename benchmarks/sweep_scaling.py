"""Sweep throughput vs device count: policy calls per second of a whole sharded sweep batch.

    python benchmarks/sweep_scaling.py --force-cpu-devices 4 --preset tiny       # 1, 2, 4 CPU "devices"
    python benchmarks/sweep_scaling.py --preset cpu --batch 16 --calls 20       # every real device count
    python benchmarks/sweep_scaling.py --devices 1,8 --towns town01,town02      # multi-town batch

One batch of `--batch` environments (seeds 0..B-1 of `--strategy` in `--towns`, round-robin when
several towns: then one multi-town env, as `run_sweep(group_towns=True)` builds) runs as ONE
jitted, vmapped episode of `--calls` policy calls, sharded over a one-axis mesh of the first d
devices (`vanderer_jax.sweep.run_batch`'s program: keys padded to a multiple of d,
`NamedSharding(mesh, P("batch"))`, parameters replicated). For each d: compile time
(`.lower().compile()`) apart, then the median of `--repeats` timed runs, each blocked on its
whole output. Throughput = batch x calls / run seconds (padded slots not counted).

`--force-cpu-devices N` sets `XLA_FLAGS=--xla_force_host_platform_device_count=N` (and
`JAX_PLATFORMS=cpu`) before jax is imported: N CPU devices share the host's cores, so scaling
beyond the number of physical cores cannot be linear. Randomly initialised nets of the preset's
sizes (throughput does not depend on the weights' values). Writes
benchmarks/results/sweep_scaling_<host>.json with the machine (`vanderer_jax.machine`).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import time


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="tiny", help="paper | cpu | cpu_fast | tiny")
    p.add_argument("--strategy", default="vanderer")
    p.add_argument("--towns", default="town01", help="comma list; several -> one multi-town batch")
    p.add_argument("--batch", type=int, default=8, help="environments (runs) in the sweep batch")
    p.add_argument("--calls", type=int, default=10, help="policy calls per run")
    p.add_argument("--devices", default=None, help="device counts, e.g. 1,2,4 (default 1,2,4,... up to all)")
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--force-cpu-devices", type=int, default=None, metavar="N",
                   help="fake N CPU devices (sets XLA_FLAGS before importing jax)")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/sweep_scaling_<host>.json)")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.force_cpu_devices:
        flags = os.environ.get("XLA_FLAGS", "")
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={args.force_cpu_devices}".strip()
        os.environ["JAX_PLATFORMS"] = "cpu"
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

    import jax
    import numpy as np

    from vanderer_jax import distributed, pretrained, sweep
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env
    from vanderer_jax.machine import machine_name

    distributed.maybe_initialize()
    n_all = jax.device_count()
    if args.devices:
        counts = [int(c) for c in args.devices.split(",")]
    else:
        counts, c = [], 1
        while c < n_all:
            counts.append(c)
            c *= 2
        counts.append(n_all)
    towns = args.towns.split(",")
    cfg = get_preset(args.preset).replace(guidance={"strategy": args.strategy}, env={"town": towns[0]})
    params = pretrained.random_params(cfg, jax.random.key(0), args.strategy)
    multi = len(towns) > 1
    env = make_env(tuple(towns) if multi else towns[0], cfg.env)
    seeds = list(range(args.batch))
    tidx = [i % len(towns) for i in seeds]
    machine = machine_name()
    load0 = os.getloadavg()[0]
    print(f"machine: {machine}; jax {jax.__version__}; {n_all} device(s); preset {args.preset}, "
          f"strategy {args.strategy}, towns {towns}, batch {args.batch} x {args.calls} calls; "
          f"load average {load0:.2f}", flush=True)

    rows = []
    for d in counts:
        mesh = distributed.make_mesh(d)
        size = distributed.padded_size(args.batch, mesh)
        bat, rep = distributed.batch_sharding(mesh), distributed.replicated(mesh)
        rk, pk = zip(*(sweep.seed_keys(s) for s in seeds))
        rk = distributed.pad_batch(np.asarray(jax.random.key_data(jax.numpy.stack(rk))), size)
        pk = distributed.pad_batch(np.asarray(jax.random.key_data(jax.numpy.stack(pk))), size)
        tt = distributed.pad_batch(np.asarray(tidx, np.int32), size)
        fn = sweep._sharded_episode_fn(cfg, env, args.calls, mesh, multi, False)
        a = (distributed.put_tree(params, rep), distributed.put_global(rk, bat),
             distributed.put_global(pk, bat), distributed.put_global(tt, bat))
        t0 = time.perf_counter()
        compiled = fn.lower(*a).compile()
        compile_s = time.perf_counter() - t0
        times, cpu = [], []
        for _ in range(args.repeats):
            c0, t0 = time.process_time(), time.perf_counter()
            out = jax.block_until_ready(compiled(*a))
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        spans = len(jax.tree.leaves(out[0])[0].sharding.device_set)
        run_s = statistics.median(times)
        row = {"devices": d, "sharded_over": spans, "batch": args.batch, "padded_batch": size,
               "calls": args.calls, "compile_s": compile_s, "run_s_median": run_s, "run_s_all": times,
               "process_cpu_s_median": statistics.median(cpu),
               "policy_calls_per_s": args.batch * args.calls / run_s,
               "load_average": os.getloadavg()[0]}
        rows.append(row)
        print(f"  devices {d}: compile {compile_s:6.1f} s | run {run_s:6.2f} s "
              f"| {row['policy_calls_per_s']:7.2f} policy calls/s", flush=True)

    base = rows[0]["policy_calls_per_s"]
    print(f"\n| devices | padded batch | compile (s) | run (s) | policy calls/s | speed-up vs {rows[0]['devices']} |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        r["speedup"] = r["policy_calls_per_s"] / base
        print(f"| {r['devices']} | {r['padded_batch']} | {r['compile_s']:.1f} | {r['run_s_median']:.2f} "
              f"| {r['policy_calls_per_s']:.2f} | {r['speedup']:.2f}x |")
    out = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                   f"sweep_scaling_{socket.gethostname()}.json")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"machine": machine, "host": socket.gethostname(), "jax": jax.__version__,
                   "platform": jax.devices()[0].platform, "device_count": n_all,
                   "forced_cpu_devices": args.force_cpu_devices, "physical_cores": os.cpu_count(),
                   "preset": args.preset, "strategy": args.strategy, "towns": towns,
                   "batch": args.batch, "calls": args.calls, "repeats": args.repeats,
                   "load_average_start": load0, "load_average_end": os.getloadavg()[0],
                   "time": time.strftime("%Y-%m-%d %H:%M:%S"), "rows": rows}, f, indent=1)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
