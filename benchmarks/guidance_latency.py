"""Latency of one jitted guided step, compile time apart, over a sweep of settings.

    python benchmarks/guidance_latency.py --preset cpu                 # the cpu preset as shipped
    python benchmarks/guidance_latency.py --preset paper --sweep       # N, L, stride, DB sweeps
    python benchmarks/guidance_latency.py --preset cpu --breakdown     # time each part on its own

Prints a table and writes JSON (benchmarks/results/guidance_latency_<host>_<preset>.json) with
the device, XLA's cost-analysis FLOP count and the achieved FLOP/s. Randomly initialised nets of
the preset's sizes: latency does not depend on the weights' values. The database is full (every
entry valid), the worst case for matching.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vanderer_jax import guidance, pretrained  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402
from vanderer_jax.machine import cpu_name  # noqa: E402

# Dense bf16 peak of the cards we are lent (FLOP/s), for the utilisation column.
PEAK_FLOPS = {"H100": 989e12, "H200": 989e12}


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        cpu = cpu_name()
        return f"cpu: {cpu} x{os.cpu_count()}"
    return f"{d.platform}: {d.device_kind}"


def peak_for(name: str):
    for k, v in PEAK_FLOPS.items():
        if k in name:
            return v
    return None


def full_memory(params, cfg, key):
    mem = guidance.init_memory(params, cfg)
    db = jax.random.normal(key, mem.database.shape)
    return mem._replace(database=db, valid=jnp.ones_like(mem.valid))


def time_compiled(compiled, args, repeats):
    out = compiled(*args)
    jax.block_until_ready(out)  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.percentile(ts, 90))


def bench_one(params, cfg, batch: int, repeats: int):
    key = jax.random.key(0)
    s = cfg.vae.image_size
    t1 = cfg.policy.context_frames
    frames = jax.random.randint(key, (t1, s, s, 3), 0, 256).astype(jnp.uint8)
    mem = full_memory(params, cfg, key)
    fn = guidance.make_guided_step(cfg, batched=batch > 1)
    if batch > 1:
        frames = jnp.broadcast_to(frames, (batch, *frames.shape))
        mem = jax.tree.map(lambda x: jnp.broadcast_to(x, (batch, *x.shape)), mem)
        keys = jax.random.split(key, batch)
    else:
        keys = key
    args = (params, frames, mem, keys)
    t0 = time.perf_counter()
    lowered = fn.lower(*args)
    compiled = lowered.compile()
    compile_s = time.perf_counter() - t0
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops", float("nan")))
    except Exception:
        flops = float("nan")
    med, p90 = time_compiled(compiled, args, repeats)
    return {"compile_s": compile_s, "median_s": med, "p90_s": p90, "flops": flops,
            "flops_per_s": flops / med if med > 0 else float("nan")}


def breakdown(params, cfg, repeats: int):
    """Each part of one guided step as its own jitted function."""
    g = cfg.guidance
    key = jax.random.key(0)
    s = cfg.vae.image_size
    frames = jax.random.randint(key, (cfg.policy.context_frames, s, s, 3), 0, 256).astype(jnp.uint8)
    mem = full_memory(params, cfg, key)
    n = g.num_candidates
    from vanderer_jax import cem, policy

    enc = jax.jit(lambda p, f: guidance.encode_frames(p, cfg, f))
    latents = enc(params, frames)
    ctx = jax.jit(lambda p, z: policy.encode_context(p.policy, cfg.policy, z))
    c_t = ctx(params, latents)
    chain = jax.random.normal(key, (cfg.policy.num_diffusion_steps, n, cfg.policy.horizon, 2))
    noise = jax.random.normal(key, (n, cfg.policy.action_dim))
    dp = jax.jit(lambda p, c, x, ch: guidance.noise_to_waypoints(p, cfg, c, x, ch))
    wps = dp(params, c_t, noise, chain)
    wm = jax.jit(lambda p, z, w, k: guidance.imagine_final_latents(p, cfg, z, w, k))
    finals = wm(params, latents, wps, key)
    vcm = jax.jit(lambda f, m: guidance.score_novelty(cfg, f, m))
    scores = vcm(finals, mem)
    upd = jax.jit(lambda st, x, sc: cem.update(st, x, sc, g.top_r, g.min_std))
    parts = {
        "vae_encode": (enc, (params, frames)),
        "context_transformer": (ctx, (params, latents)),
        f"dp_sampling (N={n}, K={cfg.policy.num_diffusion_steps})": (dp, (params, c_t, noise, chain)),
        f"world_model_rollout (N={n}, stride={g.rollout_stride})": (wm, (params, latents, wps, key)),
        f"vcm_matching (N={n} x M={g.db_capacity}, {g.cost})": (vcm, (finals, mem)),
        "cem_update": (upd, (mem.cem, noise, scores)),
    }
    out = {}
    for name, (f, a) in parts.items():
        med, p90 = time_compiled(f, a, repeats)
        out[name] = {"median_s": med, "p90_s": p90}
        print(f"  {name:55s} {med * 1e3:9.2f} ms  (p90 {p90 * 1e3:.2f})", flush=True)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--strategy", default="vanderer")
    ap.add_argument("--batch", default="1,16", help="comma list of environment batch sizes")
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--sweep", action="store_true", help="sweep N, L, rollout stride and DB size")
    ap.add_argument("--breakdown", action="store_true", help="time the parts of one step")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    base = get_preset(args.preset).replace(guidance={"strategy": args.strategy, "variance_threshold": 0.0})
    params = pretrained.random_params(base, jax.random.key(0), args.strategy)
    dev = device_name()
    peak = peak_for(dev)
    print(f"device: {dev}   jax {jax.__version__}   preset {args.preset}   strategy {args.strategy}")
    rows = []

    def run_row(label, cfg, batch):
        r = bench_one(params, cfg, batch, args.repeats)
        r.update({"setting": label, "batch": batch})
        util = f"{100 * r['flops_per_s'] / peak:6.2f}%" if peak else "   n/a"
        print(f"{label:40s} B={batch:<3d} compile {r['compile_s']:7.2f} s  median {r['median_s'] * 1e3:9.2f} ms"
              f"  p90 {r['p90_s'] * 1e3:9.2f} ms  {r['flops'] / 1e9:9.2f} GFLOP  "
              f"{r['flops_per_s'] / 1e12:7.3f} TFLOP/s  peak {util}", flush=True)
        rows.append(r)

    g = base.guidance
    for b in [int(x) for x in args.batch.split(",")]:
        run_row(f"as preset (N={g.num_candidates}, L={g.cem_iters}, s={g.rollout_stride}, M={g.db_capacity})",
                base, b)
    if args.sweep:
        for n in (8, 16, 32, 64, 128):
            run_row(f"N={n}", base.replace(guidance={"num_candidates": n, "top_r": min(g.top_r, n)}), 1)
        for L in (1, 2, 3):
            run_row(f"L={L}", base.replace(guidance={"cem_iters": L}), 1)
        h = base.policy.horizon
        for s in sorted({1, 2, 4, h}):
            run_row(f"rollout_stride={s}", base.replace(guidance={"rollout_stride": s}), 1)
        for st in sorted({1, 2, 3, 5}):
            run_row(f"wm sample_steps={st}", base.replace(world_model={"sample_steps": st}), 1)
        for m in (64, 256, 1024):
            run_row(f"M={m}", base.replace(guidance={"db_capacity": m}), 1)
    parts = None
    if args.breakdown:
        print("breakdown (each part jitted on its own):")
        parts = breakdown(params, base, args.repeats)
    out = args.out or os.path.join(os.path.dirname(__file__), "results",
                                   f"guidance_latency_{socket.gethostname()}_{args.preset}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"device": dev, "jax": jax.__version__, "preset": args.preset, "strategy": args.strategy,
                   "rows": rows, "breakdown": parts}, f, indent=2)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
