"""Benchmark: VCM novelty of N candidates against an M-entry curiosity database, per cost.

One jitted `matching.novelty` call scores all N x M pairs; it is compiled ahead
(`.lower().compile()`, timed apart) and timed over repeats with `block_until_ready`. The
baseline does the same work with a straightforward numpy loop over pairs (per pair: the full
distance matrix in matmul form with BLAS, argmin both ways, np.partition for the top-k mean).
Not a test. Writes a JSON next to the printed table:

    python benchmarks/matching.py                      # N=32, M=256, 16x16x4, stride 1
    python benchmarks/matching.py --costs paper --numpy-repeats 0 --out /tmp/m.json
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import socket
import sys
import time

import numpy as np


# ---------------------------------------------------------------- numpy baseline
def _np_top_mean(v: np.ndarray, k: int) -> float:
    if len(v) == 0:
        return 0.0
    if len(v) > k:
        v = np.partition(v, len(v) - k)[len(v) - k:]
    return float(v.mean())


def np_pair_cost(cost: str, a: np.ndarray, b: np.ndarray, k: int) -> float:
    """One (query, entry) pair, a and b flat (P, C); stride-1 matching."""
    if cost == "aligned_l2":
        return _np_top_mean(np.sqrt(((a - b) ** 2).sum(-1)), k)
    d = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * (a @ b.T)
    nab = d.argmin(1)
    nn_d = np.sqrt(((a - b[nab]) ** 2).sum(-1))
    if cost == "unmatched_far":
        return _np_top_mean(nn_d, k)
    nba = d.argmin(0)
    matched = nba[nab] == np.arange(len(a))
    if cost == "match_fraction":
        return 1.0 - matched.sum() / len(a)
    if cost == "paper":
        return _np_top_mean(nn_d[matched], k) if matched.any() else _np_top_mean(nn_d, k)
    raise ValueError(cost)


def np_novelty(cost: str, pred: np.ndarray, db: np.ndarray, valid: np.ndarray, k: int) -> np.ndarray:
    P = pred.shape[1] * pred.shape[2]
    q, e = pred.reshape(len(pred), P, -1), db.reshape(len(db), P, -1)
    out = np.full(len(q), np.inf, np.float32)
    for n in range(len(q)):
        for m in range(len(e)):
            if valid[m]:
                out[n] = min(out[n], np_pair_cost(cost, q[n], e[m], k))
    return out


# ---------------------------------------------------------------- main
def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", type=int, default=32, help="candidates")
    p.add_argument("--m", type=int, default=256, help="database entries")
    p.add_argument("--size", type=int, default=16, help="latent h = w")
    p.add_argument("--channels", type=int, default=4)
    p.add_argument("--top-k", type=int, default=None, help="default round(0.32 * patches)")
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--costs", default="paper,match_fraction,unmatched_far,aligned_l2")
    p.add_argument("--repeats", type=int, default=10)
    p.add_argument("--numpy-repeats", type=int, default=1, help="0 skips the numpy baseline")
    p.add_argument("--pair-batch", type=int, default=None, help="novelty's pair_batch (default: automatic)")
    p.add_argument("--preset-shape", choices=["cpu", "paper"], default=None,
                   help="N, M of the cpu preset's guided step (16, 128) or the paper's (32, 256)")
    p.add_argument("--compare-reference", action="store_true",
                   help="also time the per-pair kernel (kernel='direct', i.e. novelty before issue #8) "
                        "and the GEMM path (kernel='gemm'), interleaved with the default "
                        "dispatch in one process")
    p.add_argument("--out", default=None, help="JSON path (default benchmarks/results/matching_<host>.json)")
    args = p.parse_args(argv)
    if args.preset_shape:
        args.n, args.m = {"cpu": (16, 128), "paper": (32, 256)}[args.preset_shape]

    import jax

    from vanderer_jax import matching
    from vanderer_jax.machine import cpu_name

    P = args.size * args.size
    k = args.top_k or max(1, round(0.32 * P))
    costs = args.costs.split(",")
    rng = np.random.default_rng(0)
    shape = (args.size, args.size, args.channels)
    pred = rng.standard_normal((args.n, *shape)).astype(np.float32)
    db = rng.standard_normal((args.m, *shape)).astype(np.float32)
    db[: args.n // 2] = pred[: args.n // 2] + 0.05 * rng.standard_normal((args.n // 2, *shape))  # revisits
    valid = np.ones(args.m, bool)
    valid[-args.m // 8:] = False  # a not yet full ring buffer
    dev = jax.devices()[0]
    device = f"{jax.default_backend()} ({getattr(dev, 'device_kind', dev.platform)})"
    print(f"novelty: N={args.n} candidates x M={args.m} entries of {shape} latents, top_k={k}, "
          f"stride={args.stride}, pair_batch={args.pair_batch or 'auto'}")
    load0 = os.getloadavg()[0]
    print(f"cpu: {cpu_name()} ({os.cpu_count()} cores, load average {load0:.1f}); jax {jax.__version__} "
          f"backend: {device}")
    print(f"{'cost':15s} {'compile s':>10s} {'jax ms':>10s} {'numpy ms':>10s} {'ratio':>7s}  max |diff|")

    xs = [jax.device_put(x) for x in (pred, db, valid)]
    rows = []
    for cost in costs:
        fn = jax.jit(lambda p_, d_, v_, cost=cost: matching.novelty(
            p_, d_, v_, k, cost, args.stride, pair_batch=args.pair_batch))
        t0 = time.perf_counter()
        compiled = fn.lower(*xs).compile()
        compile_s = time.perf_counter() - t0
        out = compiled(*xs).block_until_ready()  # warm-up
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            compiled(*xs).block_until_ready()
            times.append(time.perf_counter() - t0)
        jax_ms = 1e3 * float(np.median(times))
        np_ms = diff = None
        if args.numpy_repeats > 0 and args.stride == 1:
            nts = []
            for _ in range(args.numpy_repeats):
                t0 = time.perf_counter()
                ref = np_novelty(cost, pred, db, valid, k)
                nts.append(time.perf_counter() - t0)
            np_ms = 1e3 * float(np.median(nts))
            diff = float(np.max(np.abs(np.asarray(out) - ref)))
        variants = {}
        if args.compare_reference:  # same process, interleaved rounds, each compiled apart
            pb = args.pair_batch or matching.default_pair_batch(cost, *shape)
            pb = min(pb, args.n * args.m)
            fns = {"default": compiled}
            for name, kernel in (("reference", "direct"), ("gemm", "gemm")):  # direct: the kernel before issue #8
                f = functools.partial(matching.novelty, top_k=k, cost=cost, stride=args.stride, pair_batch=pb,
                                      kernel=kernel)
                t0 = time.perf_counter()
                fns[name] = jax.jit(f).lower(*xs).compile()
                variants[name] = dict(compile_s=time.perf_counter() - t0, ms=[])
                fns[name](*xs).block_until_ready()
            variants["default"] = dict(compile_s=compile_s, ms=[])
            for rep in range(args.repeats):
                order = list(fns) if rep % 2 == 0 else list(fns)[::-1]
                for name in order:
                    t0 = time.perf_counter()
                    fns[name](*xs).block_until_ready()
                    variants[name]["ms"].append(1e3 * (time.perf_counter() - t0))
            for name, v in variants.items():
                v["ms_median"] = float(np.median(v["ms"]))
                v["ms_min"] = float(np.min(v["ms"]))
                v["max_abs_diff_vs_reference"] = float(np.max(np.abs(
                    np.asarray(fns[name](*xs)) - np.asarray(fns["reference"](*xs)))))
            print("   interleaved (median / min ms): " + ", ".join(
                f"{n} {v['ms_median']:.1f} / {v['ms_min']:.1f}" for n, v in variants.items()))
        ratio = np_ms / jax_ms if np_ms else None
        pb = args.pair_batch or matching.default_pair_batch(cost, *shape)
        rows.append(dict(cost=cost, pair_batch=min(pb, args.n * args.m), compile_s=compile_s, jax_ms_median=jax_ms, jax_ms_all=[1e3 * t for t in times],
                         numpy_ms=np_ms, speedup_vs_numpy=ratio, max_abs_diff=diff,
                         jax_us_per_pair=1e3 * jax_ms / (args.n * args.m), interleaved=variants or None))
        print(f"{cost:15s} {compile_s:10.2f} {jax_ms:10.1f} "
              f"{np_ms if np_ms is not None else float('nan'):10.1f} "
              f"{ratio if ratio is not None else float('nan'):6.1f}x  {diff if diff is not None else '-'}")
        sys.stdout.flush()

    result = dict(benchmark="matching.novelty", host=socket.gethostname(), cpu=cpu_name(),
                  cpu_count=os.cpu_count(), jax=jax.__version__, backend=jax.default_backend(),
                  device=device, n=args.n, m=args.m, latent=list(shape), top_k=k, stride=args.stride,
                  valid_entries=int(valid.sum()),
                  repeats=args.repeats, numpy_repeats=args.numpy_repeats, results=rows,
                  load_average_start=load0, load_average_end=os.getloadavg()[0],
                  time=time.strftime("%Y-%m-%d %H:%M:%S"))
    out_path = args.out or os.path.join(os.path.dirname(os.path.abspath(__file__)), "results",
                                        f"matching_{socket.gethostname()}.json")
    os.makedirs(os.path.dirname(os.path.abspath(out_path)), exist_ok=True)
    with open(out_path, "w") as f:
        json.dump(result, f, indent=1)
    print(f"wrote {out_path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
