"""Env throughput: policy calls/s (physics substeps + PID + coverage + one rendered frame) and
rendered frames/s (renderer alone), vmapped over batches of environments.

    python benchmarks/env_throughput.py                 # batches 1,16,256 (~2 min on a 2-core CPU)
    python benchmarks/env_throughput.py --batches 1,16,256 --image-size 128 --town town03

Compile time is measured apart (`.lower().compile()`), warm-up excluded, median of `--repeats`
timed calls, each blocked on its whole output. The device name is printed with every figure and
written with the results to benchmarks/results/env_throughput_<platform>.json.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp


def _device_name() -> str:
    d = jax.devices()[0]
    kind = getattr(d, "device_kind", d.platform)
    if d.platform == "cpu":
        return f"cpu ({platform.processor() or platform.machine()}, {os.cpu_count()} cores)"
    return f"{d.platform} {kind}"


def _timed(fn, args, repeats, feed=None):
    """Median wall seconds of `repeats` calls (outputs blocked), all wall times, and the median
    process CPU seconds (all threads; on a shared CPU it shows the work when wall time is
    inflated by other processes). `feed(out, args)` makes the next call's args."""
    out = jax.block_until_ready(fn(*args))  # warm-up
    times, cpu = [], []
    for _ in range(repeats):
        if feed is not None:
            args = feed(out, args)
        c0 = time.process_time()
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return statistics.median(times), times, statistics.median(cpu)


def bench(batch: int, env, repeats: int) -> dict:
    cfg = env.cfg
    keys = jax.random.split(jax.random.PRNGKey(0), batch)
    wps = jnp.broadcast_to(jnp.stack([jnp.arange(1, 9) * 5.0, jnp.zeros(8)], -1), (batch, 8, 2))

    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    t0 = time.perf_counter()
    reset_c = reset.lower(keys).compile()
    t_reset_compile = time.perf_counter() - t0
    state = reset_c(keys)
    jax.block_until_ready(state)
    t0 = time.perf_counter()
    step_c = step.lower(state, wps).compile()
    t_step_compile = time.perf_counter() - t0
    t_step, all_step, cpu_step = _timed(step_c, (state, wps), repeats, feed=lambda out, a: (out, a[1]))

    render = jax.jit(jax.vmap(lambda p: env.render_pose(0, p)))
    poses = state.info["pose"]
    t0 = time.perf_counter()
    render_c = render.lower(poses).compile()
    t_render_compile = time.perf_counter() - t0
    t_render, all_render, cpu_render = _timed(render_c, (poses,), repeats)

    return {
        "batch": batch,
        "step_ms": 1e3 * t_step,
        "step_ms_per_env": 1e3 * t_step / batch,
        "policy_calls_per_s": batch / t_step,
        "sim_steps_per_s": batch * cfg.substeps / t_step,
        "render_ms": 1e3 * t_render,
        "render_ms_per_frame": 1e3 * t_render / batch,
        "frames_per_s": batch / t_render,
        "step_cpu_ms": 1e3 * cpu_step,
        "render_cpu_ms": 1e3 * cpu_render,
        "compile_s": {"reset": t_reset_compile, "step": t_step_compile, "render": t_render_compile},
        "step_ms_all": [1e3 * t for t in all_step],
        "render_ms_all": [1e3 * t for t in all_render],
    }


def main(argv=None):
    from vanderer_jax.config import EnvConfig
    from vanderer_jax.env import make_env

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--batches", default="1,16,256",
                    help="comma-separated batch sizes (256 on a 2-core CPU: ~1 s per call, ~1 min in all)")
    ap.add_argument("--town", default="town01")
    ap.add_argument("--image-size", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    args = ap.parse_args(argv)
    batches = [int(b) for b in args.batches.split(",") if b]
    if not batches or min(batches) < 1:
        raise SystemExit("--batches needs positive integers, e.g. 1,16,256")

    cfg = EnvConfig(town=args.town, image_size=args.image_size)
    dev = _device_name()
    t0 = time.perf_counter()
    env = make_env(args.town, cfg)
    t_build = time.perf_counter() - t0
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"device: {dev}; jax {jax.__version__}; town {args.town}; image {cfg.image_size}px; "
          f"{cfg.substeps} substeps/call; env build {t_build:.1f} s; load average {load:.1f}")
    rows = []
    for b in batches:
        r = bench(b, env, args.repeats)
        rows.append(r)
        c = r["compile_s"]
        print(f"[{dev}] batch {b:4d}: step {r['step_ms']:8.2f} ms ({r['step_ms_per_env']:.2f} ms/env) "
              f"-> {r['policy_calls_per_s']:8.1f} policy calls/s, {r['sim_steps_per_s']:9.0f} sim steps/s | "
              f"render {r['render_ms']:8.2f} ms -> {r['frames_per_s']:8.1f} frames/s | "
              f"compile step {c['step']:.1f} s, reset {c['reset']:.1f} s, render {c['render']:.1f} s | "
              f"CPU time step {r['step_cpu_ms']:.1f} ms, render {r['render_cpu_ms']:.1f} ms")
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"env_throughput_{jax.devices()[0].platform}.json")
    with open(path, "w") as f:
        json.dump({"device": dev, "jax": jax.__version__, "town": args.town,
                   "image_size": cfg.image_size, "substeps": cfg.substeps, "render_k": cfg.render_k,
                   "env_build_s": t_build, "load_average_1min": load, "results": rows}, f, indent=1)
    print(f"wrote {path}")
    return rows


if __name__ == "__main__":
    main()
