"""A/B: unmatched_far on 3x3-neighbourhood descriptors, as shipped (one GEMM over the 9c = 36
channels per candidate x entry tile) against two forms with fewer FLOPs, which are slower
(2.49x and 1.77x the shipped time on the 2-core AMD EPYC VM; docs/performance.md):

  shift9   one c = 4 GEMM between the edge-padded maps, G[y, x, u, v] = <b(y, x), a(u, v)>
           (0.84 MFLOP per pair instead of 4.85), then the neighbourhood product as the sum of
           G over the 9 diagonal shifts (separably: 3 column shifts, then 3 row shifts)
  row3     a GEMM over the 3 horizontal neighbours (3c = 12 channels, 2.0 MFLOP per pair), then
           the sum over the 3 vertical shifts, which slices major axes only

Both give the shipped values (checked here, to float rounding). Random maps of the cpu preset's
sizes (N candidates x M entries of 16 x 16 x 4), rounds interleaved in one process.

    python benchmarks/neighbourhood_shift_ab.py --rounds 10
"""

import argparse
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from vanderer_jax import matching  # noqa: E402
from vanderer_jax.machine import cpu_steal_s, machine_name  # noqa: E402


def _box(x, h, w):  # (..., h+2, w+2) -> (..., h, w): 3x3 sums
    return sum(x[..., r:r + h, s:s + w] for r in range(3) for s in range(3))


def _tile_nn_dists(qp, bp, aa, bb, form):
    """NN distances (nc, E, h*w) of padded centred queries qp against entries bp."""
    nc, E = qp.shape[0], bp.shape[0]
    h, w = aa.shape[-2:]
    hp = h + 2
    dot = lambda b, a: lax.dot_general(b.reshape(-1, b.shape[-1]), a.reshape(-1, a.shape[-1]),  # noqa: E731
                                       (((1,), (1,)), ((), ())), precision=lax.Precision.HIGHEST)
    if form == "row3":  # qp, bp: (., h+2, w, 3c)
        g = dot(bp, qp).reshape(E, hp, w, nc, hp, w)
        cross = sum(g[:, s:s + h, :, :, s:s + h, :] for s in range(3))
    else:  # qp, bp: (., h+2, w+2, c)
        g = dot(bp, qp).reshape(E, hp, w + 2, nc, hp, w + 2)
        cols = sum(g[:, :, s:s + w, :, :, s:s + w] for s in range(3))
        cross = sum(cols[:, s:s + h, :, :, s:s + h, :] for s in range(3))
    score = bb[:, :, :, None, None, None] - 2.0 * cross  # (E, h, w, nc, h, w)
    nn = jnp.sqrt(jnp.maximum(aa[None] + jnp.min(score, axis=(1, 2)), 0.0))
    return nn.reshape(E, nc, h * w).transpose(1, 0, 2)


def shifted_novelty(q, db, top_k, form, nc=2, E=4):
    """min over entries of unmatched_far (neighbourhood descriptors) by the shifted form; no
    exact re-scoring of the best entry (this compares the search, which dominates)."""
    N, M, (h, w, _) = q.shape[0], db.shape[0], db.shape[1:]
    mu = jnp.round(jnp.mean(db, axis=(0, 1, 2)))
    pad = lambda x: jnp.pad(x - mu, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="edge")  # noqa: E731
    qp, bp = pad(q), pad(db)
    aa, bb = _box(jnp.sum(qp * qp, -1), h, w), _box(jnp.sum(bp * bp, -1), h, w)
    if form == "row3":
        qp, bp = (jnp.concatenate([p[:, :, s:s + w] for s in range(3)], -1) for p in (qp, bp))
    n_cb, n_ch = N // nc, M // E

    def tile(t):
        c0, e0 = t // n_ch * nc, t % n_ch * E
        sl = lax.dynamic_slice_in_dim
        return _tile_nn_dists(sl(qp, c0, nc), sl(bp, e0, E), sl(aa, c0, nc), sl(bb, e0, E), form)

    d = lax.map(tile, jnp.arange(n_cb * n_ch))
    d = d.reshape(n_cb, n_ch, nc, E, h * w).swapaxes(1, 2).reshape(N, M, h * w)
    return jnp.min(matching._top_k_means(d, top_k), axis=1)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--candidates", type=int, default=16)
    p.add_argument("--entries", type=int, default=128)
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "neighbourhood_shift_ab.json"))
    a = p.parse_args()
    h, w, c = 16, 16, 4
    top_k = round(0.32 * h * w)
    rng = np.random.default_rng(0)
    db = rng.normal(size=(a.entries, h, w, c)).astype(np.float32)
    q = (db[rng.integers(0, a.entries, a.candidates)] + 0.3 * rng.normal(size=(a.candidates, h, w, c))).astype(np.float32)
    valid = jnp.ones(a.entries, bool)
    desc = lambda x: matching.patch_descriptors(jnp.asarray(x), "neighbourhood")  # noqa: E731
    fns = {"shipped": jax.jit(lambda q, db: matching.novelty(desc(q), desc(db), valid, top_k, cost="unmatched_far")),
           "shift9": jax.jit(lambda q, db: shifted_novelty(q, db, top_k, "shift9")),
           "row3": jax.jit(lambda q, db: shifted_novelty(q, db, top_k, "row3"))}
    want = np.asarray(fns["shipped"](q, db))
    err = {}
    for k, f in fns.items():
        err[k] = float(np.max(np.abs(np.asarray(f(q, db)) - want) / np.abs(want)))
    steal0 = cpu_steal_s()
    times = {k: [] for k in fns}
    for _ in range(a.rounds):
        for k, f in fns.items():
            t0 = time.perf_counter()
            f(q, db).block_until_ready()
            times[k].append(time.perf_counter() - t0)
    steal1 = cpu_steal_s()
    steal = steal1 - steal0 if steal0 is not None and steal1 is not None else None
    base = np.asarray(times["shipped"])
    rows = {k: {"median_ms": 1e3 * float(np.median(v)), "paired_ratio": float(np.median(np.asarray(v) / base)),
                "max_rel_diff": err[k]} for k, v in times.items()}
    print(f"{a.candidates} candidates x {a.entries} entries, {h}x{w}x{c} maps, {a.rounds} rounds, "
          f"{machine_name()}, steal {steal:.1f} s" if steal is not None else machine_name())
    print("| form | median | paired ratio | max rel. diff vs shipped |\n|---|---|---|---|")
    for k, r in rows.items():
        print(f"| {k} | {r['median_ms']:.1f} ms | {r['paired_ratio']:.3f} | {r['max_rel_diff']:.1e} |")
    os.makedirs(os.path.dirname(a.out), exist_ok=True)
    with open(a.out, "w") as f:
        json.dump({"machine": machine_name(), "rounds": a.rounds, "candidates": a.candidates,
                   "entries": a.entries, "results": rows, "steal_s": steal, "date": time.strftime("%Y-%m-%d %H:%M:%S")}, f, indent=1)


if __name__ == "__main__":
    main()
