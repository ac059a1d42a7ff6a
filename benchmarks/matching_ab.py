"""A/B timing of VCM novelty: this checkout's `vanderer_jax.matching` against an older copy of
the module, in one process, calls interleaved (order flipped every round), so that a noisy or
throttled machine slows both alike. Prints wall and CPU-time medians and the paired ratio.

    git show <rev>:vanderer_jax/matching.py > /tmp/matching_old.py
    python benchmarks/matching_ab.py --old /tmp/matching_old.py --rounds 30

Or this checkout's `novelty` at several tile sizes (`pair_batch`), interleaved the same way, each
against the first listed:

    python benchmarks/matching_ab.py --pair-batches 4,1,2,8,16 --rounds 20

Shapes default to the cpu preset's guided step (N = 16 candidates, M = 128 entries, 16x16x4
latents, neighbourhood descriptors, unmatched_far, top-k = 32 % of the patches); half the
candidates have a near revisit in the database.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _ab import paired_summary  # noqa: E402
from vanderer_jax import matching as new  # noqa: E402
from vanderer_jax.machine import cpu_steal_s, machine_name  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--old", default=None, help="path of the older matching.py")
    p.add_argument("--pair-batches", default=None,
                   help="instead of --old: comma list of pair_batch values of this checkout's novelty")
    p.add_argument("--rounds", type=int, default=30)
    p.add_argument("--n", type=int, default=16)
    p.add_argument("--m", type=int, default=128)
    p.add_argument("--cost", default="unmatched_far")
    p.add_argument("--descriptor", default="neighbourhood")
    p.add_argument("--out", default=None, help="JSON path (default: none)")
    a = p.parse_args(argv)
    if (a.old is None) == (a.pair_batches is None):
        raise SystemExit("give one of --old PATH or --pair-batches LIST")
    if a.old is not None:
        if not os.path.exists(a.old):
            raise SystemExit(f"--old {a.old}: no such file")
        spec = importlib.util.spec_from_file_location("matching_old", a.old)
        old = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(old)
        variants = {"old": (old, None), "new": (new, None)}
    else:
        try:
            pbs = [int(x) for x in a.pair_batches.split(",") if x]
        except ValueError:
            raise SystemExit(f"--pair-batches {a.pair_batches!r}: expected integers, e.g. 4,1,2,8") from None
        if not pbs or min(pbs) < 1:
            raise SystemExit(f"--pair-batches {a.pair_batches!r}: expected positive integers")
        variants = {f"pair_batch={b}": (new, b) for b in pbs}

    h, c = 16, 4
    k = round(0.32 * h * h)
    rng = np.random.default_rng(0)
    lat = rng.standard_normal((a.n, h, h, c)).astype(np.float32)
    dbl = rng.standard_normal((a.m, h, h, c)).astype(np.float32)
    dbl[: a.n // 2] = lat[: a.n // 2] + 0.05 * rng.standard_normal((a.n // 2, h, h, c))
    args = (jnp.asarray(lat), jnp.asarray(dbl), jnp.ones(a.m, bool))
    fns = {}
    for name, (mod, pb) in variants.items():
        def f(q, d, v, mod=mod, pb=pb):  # the guided step's VCM part: descriptors + novelty
            kw = {} if pb is None else {"pair_batch": pb}
            return mod.novelty(mod.patch_descriptors(q, a.descriptor), mod.patch_descriptors(d, a.descriptor),
                               v, k, a.cost, **kw)
        fns[name] = jax.jit(f).lower(*args).compile()
    vals = {n: np.asarray(f(*args)) for n, f in fns.items()}
    steal0 = cpu_steal_s()
    wall = {n: [] for n in fns}
    cpu = {n: [] for n in fns}
    for r in range(a.rounds):
        for n in (list(fns) if r % 2 == 0 else list(fns)[::-1]):  # order flipped every round
            c0, t0 = time.process_time(), time.perf_counter()
            fns[n](*args).block_until_ready()
            wall[n].append(1e3 * (time.perf_counter() - t0))
            cpu[n].append(1e3 * (time.process_time() - c0))
    summary = {n: {"median_ms": float(np.median(wall[n])), "p90_ms": float(np.percentile(wall[n], 90)),
                   "min_ms": float(np.min(wall[n])), "cpu_median_ms": float(np.median(cpu[n]))} for n in fns}
    names = list(fns)
    ref, others = (("old", ["new"]) if a.old is not None else (names[0], names[1:]))
    paired = {n: paired_summary(wall, ref)[n]["paired_ratio"] for n in others}
    diff = {n: float(np.max(np.abs(vals[n] - vals[ref]))) for n in others}
    print(f"device {machine_name()}, N={a.n} M={a.m} {a.cost}+{a.descriptor}, {a.rounds} rounds")
    for n, s in summary.items():
        print(f"  {n}: median {s['median_ms']:7.1f} ms  p90 {s['p90_ms']:7.1f}  min {s['min_ms']:7.1f}  "
              f"cpu-time median {s['cpu_median_ms']:7.1f} ms")
    steal = None if steal0 is None else cpu_steal_s() - steal0
    if steal is not None:
        print(f"  CPU time stolen by the VM's host during the timed rounds: {steal:.1f} s")
    for n in others:
        print(f"  paired ratio {n} / {ref} (median over rounds): {paired[n]:.3f}; "
              f"max |difference| of the novelty {diff[n]:.2e}")
    if a.out:
        with open(a.out, "w") as fh:
            # --old: one ratio and one difference (new against old); --pair-batches: one per variant
            one = a.old is not None
            json.dump({"machine": machine_name(), "args": vars(a), "summary": summary,
                       "paired_ratio": paired["new"] if one else paired,
                       "max_abs_diff": diff["new"] if one else diff, "reference": ref,
                       "cpu_steal_s": steal, "wall_ms": wall, "cpu_ms": cpu}, fh)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
