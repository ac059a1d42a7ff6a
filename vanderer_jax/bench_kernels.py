"""`vanderer bench-kernels`: compile time and latency of the jitted core kernels on this machine.

Times one guided step's kernels at the paper's per-step sizes: the K-step DDPM chain for N
candidates (with a small stand-in eps network), the VCM novelty of N predicted latents against the
database, and one CEM update. Each is compiled ahead (`.lower().compile()`, timed apart), warmed up,
then timed over repeats with `block_until_ready`; the median is reported with the device.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np

from vanderer_jax.machine import cpu_name


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from vanderer_jax.config import COSTS, GuidanceConfig

    g = GuidanceConfig()
    parser.add_argument("--candidates", type=int, default=g.num_candidates, help="N (default %(default)s)")
    parser.add_argument("--db", type=int, default=64, help="database entries M for novelty (default %(default)s)")
    parser.add_argument("--latent", type=int, default=16, help="latent h = w (default %(default)s)")
    parser.add_argument("--channels", type=int, default=4)
    parser.add_argument("--cost", choices=COSTS, default=g.cost)
    parser.add_argument("--stride", type=int, default=g.match_stride)
    parser.add_argument("--steps", type=int, default=10, help="DDPM steps K (default %(default)s)")
    parser.add_argument("--horizon", type=int, default=8, help="action sequence length H")
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--use-cache", action="store_true",
                        help="keep the persistent compilation cache on (compile times then measure cache hits)")


def _time(fn, args, repeats: int):
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    import jax

    jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return compile_s, 1e3 * float(np.median(times))


def run(args: argparse.Namespace) -> int:
    import jax
    import jax.numpy as jnp

    from vanderer_jax import cem, ddpm, matching
    from vanderer_jax.config import GuidanceConfig

    if not args.use_cache:
        jax.config.update("jax_enable_compilation_cache", False)
    for name in ("candidates", "db", "latent", "channels", "steps", "horizon", "repeats", "stride"):
        if getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    N, H, K = args.candidates, args.horizon, args.steps
    g = GuidanceConfig()
    top_r = min(g.top_r, N)
    key = jax.random.PRNGKey(0)
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    rows = []

    # DDPM chain: a 2-layer MLP over the flattened (H, 2) action stands in for the UNet
    sched = ddpm.make_schedule(K, "squaredcos_cap_v2")
    D, W = 2 * H, 64
    w1 = jax.random.normal(k1, (D + 1, W)) / np.sqrt(D + 1)
    w2 = jax.random.normal(k2, (W, D)) / np.sqrt(W)

    def eps_fn(x, t):
        flat = x.reshape(x.shape[0], D)
        h = jnp.tanh(jnp.concatenate([flat, jnp.full((x.shape[0], 1), t / K, x.dtype)], -1) @ w1)
        return (h @ w2).reshape(x.shape)

    x_T = jax.random.normal(k3, (N, H, 2))
    noises = ddpm.draw_chain_noise(k4, K, x_T.shape)
    f = jax.jit(lambda x, z: ddpm.sample(sched, eps_fn, x, noises=z))
    rows.append((f"ddpm.sample K={K}, N={N} x ({H},2)", *_time(f, (x_T, noises), args.repeats)))

    # novelty of N predicted latents against the database
    shape = (args.latent, args.latent, args.channels)
    P = args.latent * args.latent
    top_k = g.top_k(P)
    rng = np.random.default_rng(0)
    pred = jnp.asarray(rng.standard_normal((N, *shape)), jnp.float32)
    db = jnp.asarray(rng.standard_normal((args.db, *shape)), jnp.float32)
    valid = jnp.ones((args.db,), bool)
    f = jax.jit(lambda p, d, v: matching.novelty(p, d, v, top_k, args.cost, args.stride))
    rows.append((f"novelty {args.cost} N={N} x M={args.db} of {shape}, top_k={top_k}",
                 *_time(f, (pred, db, valid), args.repeats)))

    # CEM update over the 2H-dim initial noise
    state = cem.init(D)
    samples = cem.sample(state, k5, N)
    scores = -jnp.sum(samples**2, -1)
    f = jax.jit(lambda s, x, y: cem.update(s, x, y, top_r, g.min_std))
    rows.append((f"cem.update N={N}, dim={D}, top_r={top_r}", *_time(f, (state, samples, scores), args.repeats)))

    dev = jax.devices()[0]
    print(f"device: {jax.default_backend()} ({getattr(dev, 'device_kind', dev.platform)}); "
          f"cpu: {cpu_name()} ({os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}); jax {jax.__version__}; "
          f"compilation cache {'on' if args.use_cache else 'off'}; median of {args.repeats}")
    width = max(len(r[0]) for r in rows)
    print(f"{'kernel':{width}s}  {'compile s':>9s}  {'median ms':>9s}")
    for name, c, ms in rows:
        print(f"{name:{width}s}  {c:9.2f}  {ms:9.3f}")
    return 0
