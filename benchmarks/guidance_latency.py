"""Latency of one jitted guided step, compile time apart, over a sweep of settings.

    python benchmarks/guidance_latency.py --preset cpu --quick            # a few points, CPU (minutes)
    python benchmarks/guidance_latency.py --preset paper --full           # every sweep, single + batch 16 (GPU)
    python benchmarks/guidance_latency.py --preset cpu --breakdown        # time each part on its own
    python benchmarks/guidance_latency.py --preset cpu --compare-cache    # latent cache before/after

Each row: median and p90 of one call of the jitted step (as the drivers call it: the newest frame
only, the context latents cached in the memory, the memory donated and threaded from call to call;
`--frames window` re-encodes all T+1 context frames instead), the compile time (lower + compile,
apart), XLA's cost-analysis FLOP count (`compiled.cost_analysis()`; XLA counts a while/scan loop
body once, so it under-counts the K-step DDPM and the rollout scans) and the achieved FLOP/s
against a peak figure (`--peak-flops`; defaults: H100/H200 TF32 dense, since the nets run in
float32, and for CPUs cores x clock x FMA width).

Sweeps: N (8, 16, 32, 64, 128), L (1, 2, 3), world-model sample steps (1, 2, 3, 5), rollout
stride (1, 2, 4, H) and database size M (64, 256, 1024), each at the batch sizes of
`--sweep-batch`. Randomly initialised nets of the preset's sizes (`pretrained.random_params`):
latency does not depend on the weights' values, and the paper preset has no shipped weights. The
database is full (every entry valid), the worst case for matching.

Writes JSON (benchmarks/results/guidance_latency_<host>_<preset>[_<tag>].json) with the device,
the rows and the breakdown.
"""

from __future__ import annotations

import argparse
import functools
import os
import socket
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vanderer_jax import guidance, pretrained  # noqa: E402
from vanderer_jax.atomic import atomic_write_json  # noqa: E402
from vanderer_jax.config import cost_spec, get_preset, parse_cost_spec  # noqa: E402
from vanderer_jax.machine import cpu_name, cpu_steal_s  # noqa: E402

# Dense peaks of the cards we are lent (FLOP/s). The nets run in float32; XLA on Hopper runs
# float32 matmuls as TF32 by default, so TF32 is the default ceiling (bf16 would be 2x).
PEAK_FLOPS = {"H100": 494.7e12, "H200": 494.7e12}
PEAK_NOTE = {"H100": "TF32 dense (bf16 989 TFLOP/s)", "H200": "TF32 dense (bf16 989 TFLOP/s)"}


def device_name() -> str:
    d = jax.devices()[0]
    if d.platform == "cpu":
        return f"cpu: {cpu_name()} x{_cpu_cores()}"
    return f"{d.platform}: {d.device_kind}"


def _cpu_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def cpu_peak_estimate() -> tuple[float, str]:
    """cores x clock x float32 FLOP/cycle (2 FMA units: 64 with AVX-512, 32 with AVX2, else 8)."""
    mhz, flags = 2000.0, ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("cpu MHz") and mhz == 2000.0:
                    mhz = float(line.split(":", 1)[1])
                elif line.startswith("flags") and not flags:
                    flags = line
    except OSError:
        pass
    per_cycle = 64 if "avx512f" in flags else 32 if "avx2" in flags else 8
    cores = _cpu_cores()
    return cores * mhz * 1e6 * per_cycle, f"estimate: {cores} cores x {mhz / 1e3:.2f} GHz x {per_cycle} FLOP/cycle"


def peak_for(name: str, override: float | None):
    if override:
        return override, "--peak-flops"
    for k, v in PEAK_FLOPS.items():
        if k in name:
            return v, PEAK_NOTE[k]
    if name.startswith("cpu"):
        return cpu_peak_estimate()
    return None, "unknown device: pass --peak-flops"


def full_memory(params, cfg, key):
    """A steady-state memory: full database, a filled latent cache."""
    mem = guidance.init_memory(params, cfg)
    k1, k2 = jax.random.split(key)
    db = jax.random.normal(k1, mem.database.shape)
    def fill(x, k):  # raw frames (NoMaD) or latents; vanderer_nomad carries both
        if x.dtype == jnp.uint8:
            return jax.random.randint(k, x.shape, 0, 256).astype(jnp.uint8)
        return jax.random.normal(k, x.shape)

    leaves, tree = jax.tree.flatten(mem.context)
    ctx = jax.tree.unflatten(tree, [fill(x, k) for x, k in zip(leaves, jax.random.split(k2, len(leaves)))])
    return mem._replace(database=db, valid=jnp.ones_like(mem.valid), context=ctx,
                        has_context=jnp.ones((), bool))


def time_compiled(compiled, args, repeats, thread_memory=False):
    """Median and p90 of `repeats` calls after one warm-up. With `thread_memory`, args[2] is a
    (donated) memory and each call gets the memory the previous call returned, as a driver does."""
    args = list(args)

    def call():
        out = compiled(*args)
        if thread_memory:
            args[2] = out[1]
        return out

    jax.block_until_ready(call())  # warm-up
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts)), float(np.percentile(ts, 90)), ts


def step_inputs(params, cfg, batch: int, frames_mode: str = "newest"):
    key = jax.random.key(0)
    s = cfg.vae.image_size
    t1 = cfg.policy.context_frames
    shape = (s, s, 3) if frames_mode == "newest" else (t1, s, s, 3)
    frames = jax.random.randint(key, shape, 0, 256).astype(jnp.uint8)
    mem = full_memory(params, cfg, key)
    if batch > 1:
        frames = jnp.broadcast_to(frames, (batch, *frames.shape))
        mem = jax.tree.map(lambda x: jnp.array(jnp.broadcast_to(x, (batch, *x.shape))), mem)
        keys = jax.random.split(key, batch)
    else:
        keys = key
    return params, frames, mem, keys


def compile_step(params, cfg, batch: int, frames_mode: str = "newest"):
    """(compiled step, its inputs, compile seconds, XLA FLOPs)."""
    fn = guidance.make_guided_step(cfg, batched=batch > 1, donate=True)
    args = step_inputs(params, cfg, batch, frames_mode)
    t0 = time.perf_counter()
    compiled = fn.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops", float("nan")))
    except Exception:
        flops = float("nan")
    return compiled, args, compile_s, flops


def bench_one(params, cfg, batch: int, repeats: int, frames_mode: str = "newest"):
    compiled, args, compile_s, flops = compile_step(params, cfg, batch, frames_mode)
    med, p90, _ = time_compiled(compiled, args, repeats, thread_memory=True)
    return {"compile_s": compile_s, "median_s": med, "p90_s": p90, "flops": flops,
            "flops_per_s": flops / med if med > 0 else float("nan"), "frames": frames_mode}


def compare_cache(params, cfg, batch: int, rounds: int, per_round: int):
    """Before/after of the latent cache in ONE process, interleaved: each round times
    `per_round` calls of the window path (all T+1 frames re-encoded, the behaviour before the
    cache) then `per_round` calls of the newest-frame path, so machine-load drift hits both."""
    c_old, a_old, comp_old, _ = compile_step(params, cfg, batch, "window")
    c_new, a_new, comp_new, _ = compile_step(params, cfg, batch, "newest")
    a_old, a_new = list(a_old), list(a_new)
    for c, a in ((c_old, a_old), (c_new, a_new)):  # warm-up
        out = c(*a)
        a[2] = out[1]
        jax.block_until_ready(out)
    t_old, t_new = [], []
    for r in range(rounds):
        order = ((c_old, a_old, t_old), (c_new, a_new, t_new))
        for c, a, ts in (order if r % 2 == 0 else order[::-1]):
            for _ in range(per_round):
                t0 = time.perf_counter()
                out = c(*a)
                jax.block_until_ready(out)
                ts.append(time.perf_counter() - t0)
                a[2] = out[1]
    res = {
        "batch": batch, "rounds": rounds, "per_round": per_round,
        "window_reencode": {"median_s": float(np.median(t_old)), "p90_s": float(np.percentile(t_old, 90)),
                            "compile_s": comp_old},
        "newest_cached": {"median_s": float(np.median(t_new)), "p90_s": float(np.percentile(t_new, 90)),
                          "compile_s": comp_new},
    }
    res["saving_s"] = res["window_reencode"]["median_s"] - res["newest_cached"]["median_s"]
    return res


WM_VARIANT_TOKENS = {"f32": ("compute_dtype", "float32"), "bf16": ("compute_dtype", "bfloat16"),
                     "unroll": ("unroll", True)}


def parse_wm_variant(spec: str) -> dict:
    """'bf16+unroll' -> {"compute_dtype": "bfloat16", "unroll": True} (world-model overrides)."""
    out = {"compute_dtype": "float32", "unroll": False}
    for tok in spec.split("+"):
        if tok not in WM_VARIANT_TOKENS:
            raise SystemExit(f"--wm-variants: unknown token {tok!r} in {spec!r}; "
                             f"join tokens of {sorted(WM_VARIANT_TOKENS)} with '+'")
        k, v = WM_VARIANT_TOKENS[tok]
        out[k] = v
    return out


def wm_variant_name(wm_cfg) -> str:
    return ("bf16" if wm_cfg.compute_dtype == "bfloat16" else "f32") + ("+unroll" if wm_cfg.unroll else "")


def breakdown(params, cfg, repeats: int, wm_variants=()):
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
    enc1 = jax.jit(lambda p, f, m: guidance.context_latents(p, cfg, f, m)[0])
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
    t1 = cfg.policy.context_frames
    parts = {
        f"vae_encode ({t1} context frames, no cache)": (enc, (params, frames)),
        "vae_encode (newest frame + latent cache push)": (enc1, (params, frames[-1], mem)),
        "context_transformer": (ctx, (params, latents)),
        f"dp_sampling (N={n}, K={cfg.policy.num_diffusion_steps})": (dp, (params, c_t, noise, chain)),
        f"world_model_rollout (N={n}, stride={g.rollout_stride}, steps={cfg.world_model.sample_steps})":
            (wm, (params, latents, wps, key)),
        **{f"world_model_rollout ({v})": (jax.jit(functools.partial(
            lambda c, p, z, w, k: guidance.imagine_final_latents(p, c, z, w, k),
            cfg.replace(world_model=parse_wm_variant(v)))), (params, latents, wps, key))
           for v in wm_variants if v != wm_variant_name(cfg.world_model)},
        f"vcm_matching (N={n} x M={g.db_capacity}, {g.cost})": (vcm, (finals, mem)),
        "cem_update": (upd, (mem.cem, noise, scores)),
    }
    out = {}
    for name, (f, a) in parts.items():
        med, p90, _ = time_compiled(f, a, repeats)
        out[name] = {"median_s": med, "p90_s": p90}
        print(f"  {name:62s} {med * 1e3:9.2f} ms  (p90 {p90 * 1e3:.2f})", flush=True)
    return out


def _ranks(x):
    return np.argsort(np.argsort(x, kind="stable"), kind="stable").astype(np.float64)


def spearman(a, b) -> float:
    """Spearman rho of two score vectors (finite entries only)."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    ra, rb = _ranks(a[ok]), _ranks(b[ok])
    if ok.sum() < 3 or ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def dtype_ranking_agreement(town: str, calls: int, every: int, seed: int = 0):
    """Does a bfloat16 world model rank the candidates as the float32 one does? Shipped cpu-preset
    weights, one float32 VANDERER drive in `town`; every `every` calls the same N policy candidates
    are rolled out by both world models (same keys) and scored by the preset's VCM cost against the
    same memory. Returns per-state Spearman rho, whether the top pick agrees, the float32 rank of
    bf16's pick, and the relative L2 difference of the imagined final latents."""
    from vanderer_jax import policy
    from vanderer_jax.env import make_env

    cfg = get_preset("cpu").replace(guidance={"strategy": "vanderer"})
    params, cfg, _ = pretrained.load_params(cfg, "vanderer", town)
    bf = cfg.replace(world_model={"compute_dtype": "bfloat16"})
    env = make_env(town, cfg.env)
    step = guidance.make_guided_step(cfg)
    reset, env_step = jax.jit(env.reset), jax.jit(env.step)
    n = cfg.guidance.num_candidates

    @jax.jit
    def candidates(params, frames, memory, key):
        z = guidance.context_latents(params, cfg, frames, memory)[0]
        k1, k2 = jax.random.split(key)
        chain = jax.random.normal(k1, (cfg.policy.num_diffusion_steps, n, cfg.policy.horizon, 2))
        noise = jax.random.normal(k2, (n, cfg.policy.action_dim))
        c_t = policy.encode_context(params.policy, cfg.policy, z)
        return z, guidance.noise_to_waypoints(params, cfg, c_t, noise, chain)

    def scorer(c):
        return jax.jit(lambda p, z, w, k, m: (lambda f: (f, guidance.score_novelty(c, f, m)))(
            guidance.imagine_final_latents(p, c, z, w, k)))

    score32, score16 = scorer(cfg), scorer(bf)
    key = jax.random.key(seed)
    state = reset(jax.random.fold_in(key, 0))
    memory = guidance.init_memory(params, cfg)
    rows = []
    for i in range(calls):
        if i >= every and i % every == 0:
            k = jax.random.fold_in(key, 10_000 + i)
            z, wps = candidates(params, state.obs["rgb"], memory, k)
            f32, s32 = score32(params, z, wps, k, memory)
            f16, s16 = score16(params, z, wps, k, memory)
            s32, s16 = np.asarray(s32), np.asarray(s16)
            pick16 = int(np.argmax(s16))
            rows.append({"call": i, "spearman": spearman(s32, s16),
                         "top1_agree": bool(pick16 == int(np.argmax(s32))),
                         "f32_rank_of_bf16_pick": int(_ranks(-s32)[pick16]),  # 0 = float32's best
                         "latent_rel_l2": float(jnp.linalg.norm(f16 - f32) / jnp.linalg.norm(f32))})
        wp, memory, _ = step(params, state.obs["rgb"], memory, jax.random.fold_in(key, i + 1))
        state = env_step(state, wp)
    return rows


def sweep_points(base, quick: bool):
    """(label, cfg) of the sweeps; --quick keeps a few points of each axis."""
    g = base.guidance
    h = base.policy.horizon
    ns = (8, 32) if quick else (8, 16, 32, 64, 128)
    ls = (1, 2) if quick else (1, 2, 3)
    steps = (1, 3) if quick else (1, 2, 3, 5)
    strides = (4, h) if quick else sorted({1, 2, 4, h})
    ms = (64, 256) if quick else (64, 256, 1024)
    pts = []
    for n in ns:
        pts.append((f"N={n}", base.replace(guidance={"num_candidates": n, "top_r": min(g.top_r, n)})))
    for L in ls:
        pts.append((f"L={L}", base.replace(guidance={"cem_iters": L})))
    for st in steps:
        pts.append((f"wm sample_steps={st}", base.replace(world_model={"sample_steps": st})))
    for s in strides:
        if h % s == 0:
            pts.append((f"rollout_stride={s}", base.replace(guidance={"rollout_stride": s})))
    for m in ms:
        pts.append((f"M={m}", base.replace(guidance={"db_capacity": m})))
    return pts


def random_params_cached(cfg, strategy, path=None):
    """`pretrained.random_params(cfg, key(0), strategy)`, kept in `path` between processes (the same
    values: the file is only read into shape templates)."""
    from vanderer_jax.train import checkpoint

    def nets(gp):  # the file holds the nets this strategy has (GuidanceParams' None fields left out)
        return {k: v for k, v in gp._asdict().items() if v is not None}

    if path and os.path.exists(path):
        try:
            tmpl = pretrained.param_templates(cfg, strategy)
            loaded, man = checkpoint.load_params(path, nets(tmpl))
            if man.get("preset") == cfg.name and man.get("strategy") == strategy:
                print(f"random nets from {path}")
                return tmpl._replace(**loaded)
        except ValueError as e:  # another preset's or a broken file: make new ones
            print(f"ignoring {path}: {e}")
    params = pretrained.random_params(cfg, jax.random.key(0), strategy)
    if path:
        os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
        checkpoint.save_params(path, nets(params), {"preset": cfg.name, "strategy": strategy})
    return params


def main(argv=None):
    steal0 = cpu_steal_s()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--strategy", default="vanderer")
    ap.add_argument("--batch", default="1,16", help="comma list of environment batch sizes (preset row)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per row (default 10; --quick: 5)")
    ap.add_argument("--frames", choices=("newest", "window"), default="newest",
                    help="newest: the newest frame only, context latents cached (the drivers' path); "
                         "window: all T+1 context frames re-encoded each call")
    ap.add_argument("--sweep", action="store_true", help="sweep N, L, WM sample steps, rollout stride, DB size")
    ap.add_argument("--quick", action="store_true", help="a few sweep points, batch 1, 5 repeats (CPU)")
    ap.add_argument("--full", action="store_true", help="every sweep point at batch 1 and 16 (GPU)")
    ap.add_argument("--sweep-batch", default=None, help="batch sizes of the sweep rows (default 1; --full: 1,16)")
    ap.add_argument("--breakdown", action="store_true", help="time the parts of one step")
    ap.add_argument("--compare-cache", action="store_true",
                    help="latent cache before/after, interleaved in this process")
    ap.add_argument("--compare-rounds", type=int, default=6)
    ap.add_argument("--peak-flops", type=float, default=None, help="peak FLOP/s for the utilisation column")
    ap.add_argument("--costs", default=None,
                    help="comma list of COST[+DESCRIPTOR]: the preset row once per VCM cost (default: the preset's)")
    ap.add_argument("--compare-dtype", action="store_true",
                    help="the preset row with the world model in float32 and in bfloat16, plus the "
                         "novelty-ranking agreement of the two on shipped cpu-preset weights")
    ap.add_argument("--wm-variants", default=None,
                    help="comma list of world-model variants for the preset row, each tokens of "
                         "f32|bf16|unroll joined by '+' (e.g. f32,bf16,bf16+unroll); "
                         "--compare-dtype alone means f32,bf16")
    ap.add_argument("--rank-town", default="town01")
    ap.add_argument("--rank-calls", type=int, default=41, help="length of the drive of --compare-dtype")
    ap.add_argument("--rank-every", type=int, default=5, help="compare the rankings every this many calls")
    ap.add_argument("--params-cache", default=None,
                    help="msgpack file of the random nets: loaded when it exists, else written; "
                         "saves the op-by-op flax init (~40-50 s for the paper preset) in later processes")
    ap.add_argument("--tag", default="", help="suffix of the JSON file name")
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    if args.repeats is None:
        args.repeats = 5 if args.quick else 10
    if args.quick:
        args.sweep = True
    if args.full:
        args.sweep = True
    sweep_batch = [int(x) for x in (args.sweep_batch or ("1,16" if args.full else "1")).split(",")]

    base = get_preset(args.preset).replace(guidance={"strategy": args.strategy, "variance_threshold": 0.0})
    params = random_params_cached(base, args.strategy, args.params_cache)
    dev = device_name()
    peak, peak_note = peak_for(dev, args.peak_flops)
    print(f"device: {dev}   jax {jax.__version__}   preset {args.preset}   strategy {args.strategy}   "
          f"frames {args.frames}")
    print(f"peak: {peak / 1e12:.3f} TFLOP/s ({peak_note})" if peak else f"peak: n/a ({peak_note})")
    print("FLOPs: XLA cost analysis of the compiled step (scan/while bodies counted once)")
    rows = []
    tag = f"_{args.tag}" if args.tag else ""
    out = args.out or os.path.join(os.path.dirname(__file__), "results",
                                   f"guidance_latency_{socket.gethostname()}_{args.preset}{tag}.json")
    if os.path.isdir(out):  # --out may name a folder (e.g. the device's $OUT)
        out = os.path.join(out, f"guidance_latency_{socket.gethostname()}_{args.preset}{tag}.json")
    os.makedirs(os.path.dirname(out) or ".", exist_ok=True)
    env_flags = os.environ.get("XLA_FLAGS", "")

    def write(cache=None, parts=None, ranking=None, steal=None, complete=False):
        # after every row too: a run cut short by a device call's time limit keeps its rows
        atomic_write_json(out, {
            "device": dev, "jax": jax.__version__, "preset": args.preset, "strategy": args.strategy,
            "peak_flops": peak, "peak_note": peak_note, "frames": args.frames, "xla_flags": env_flags,
            "load_avg": os.getloadavg(), "cpu_steal_s": steal, "complete": complete, "rows": rows,
            "latent_cache": cache, "breakdown": parts, "dtype_ranking": ranking}, indent=2, sort_keys=False)

    def run_row(label, cfg, batch):
        r = bench_one(params, cfg, batch, args.repeats, args.frames)
        r.update({"setting": label, "batch": batch,
                  "utilisation": r["flops_per_s"] / peak if peak else None})
        util = f"{100 * r['flops_per_s'] / peak:6.2f}%" if peak else "   n/a"
        print(f"{label:40s} B={batch:<3d} compile {r['compile_s']:7.2f} s  median {r['median_s'] * 1e3:9.2f} ms"
              f"  p90 {r['p90_s'] * 1e3:9.2f} ms  {r['flops'] / 1e9:9.3f} GFLOP  "
              f"{r['flops_per_s'] / 1e12:7.4f} TFLOP/s  peak {util}", flush=True)
        rows.append(r)
        write()

    g = base.guidance
    if args.wm_variants:
        variants = [v for v in args.wm_variants.split(",") if v]
    elif args.compare_dtype:
        variants = ["f32", "bf16"]
    else:
        variants = [wm_variant_name(base.world_model)]
    for v in variants:
        parse_wm_variant(v)  # bad tokens fail before any compile
    if env_flags:
        print(f"XLA_FLAGS: {env_flags}")
    for spec in (args.costs.split(",") if args.costs else [None]):
        for v in variants:
            cfg = base.replace(guidance=parse_cost_spec(spec)) if spec else base
            cfg = cfg.replace(world_model=parse_wm_variant(v))
            for b in [int(x) for x in args.batch.split(",") if x]:
                run_row(f"as preset (N={g.num_candidates}, L={g.cem_iters}, s={g.rollout_stride}, "
                        f"K_wm={base.world_model.sample_steps}, M={g.db_capacity}, {cost_spec(cfg.guidance)}, "
                        f"wm {v})", cfg, b)
    ranking = None
    if args.compare_dtype:
        ranking = dtype_ranking_agreement(args.rank_town, args.rank_calls, args.rank_every)
        for r in ranking:
            print(f"  bf16 vs f32 world model, {args.rank_town} call {r['call']:3d}: Spearman {r['spearman']:.3f}  "
                  f"top-1 agree {r['top1_agree']}  f32 rank of bf16 pick {r['f32_rank_of_bf16_pick']}  "
                  f"latent rel L2 {r['latent_rel_l2']:.4f}", flush=True)
        rho = [r["spearman"] for r in ranking if np.isfinite(r["spearman"])]
        print(f"bf16 vs f32 ranking over {len(ranking)} states: median Spearman "
              f"{np.median(rho) if rho else float('nan'):.3f}, top-1 agreement "
              f"{np.mean([r['top1_agree'] for r in ranking]):.2f}", flush=True)
    if args.sweep:
        for label, cfg in sweep_points(base, args.quick):
            for b in sweep_batch:
                run_row(label, cfg, b)
    cache = None
    if args.compare_cache:
        cache = compare_cache(params, base, 1, args.compare_rounds, max(2, args.repeats // 2))
        w, c = cache["window_reencode"], cache["newest_cached"]
        print(f"latent cache, interleaved ({cache['rounds']} rounds x {cache['per_round']} calls each): "
              f"re-encode window median {w['median_s'] * 1e3:.1f} ms (p90 {w['p90_s'] * 1e3:.1f}), "
              f"newest frame + cache {c['median_s'] * 1e3:.1f} ms (p90 {c['p90_s'] * 1e3:.1f}), "
              f"saving {cache['saving_s'] * 1e3:.1f} ms", flush=True)
    parts = None
    if args.breakdown:
        print("breakdown (each part jitted on its own):")
        parts = breakdown(params, base, args.repeats, variants)
    steal = None if steal0 is None else cpu_steal_s() - steal0
    if steal is not None:
        print(f"CPU time stolen by the VM's host during this run: {steal:.1f} s"
              + ("  (timings are unreliable)" if steal > 2 else ""))
    write(cache, parts, ranking, steal, complete=True)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
