"""A/B timing of the nets' building blocks: this checkout's attention (`nets/layers.py`'s
`attend` / `attend_parts`) and / or UNet (`nets/unet1d.py`) against older copies of those
files, in one process, calls interleaved (order flipped every round), so that a noisy or
throttled machine slows both alike. Times the world-model rollout, the DP sampling and the whole
guided step (cpu preset by default, shipped weights), and checks that the two agree: max
|new - old| of the imagined latents, of the sampled waypoints and of the novelty scores, and
whether the candidates' novelty ranking is the same.

    git show <rev>:vanderer_jax/nets/layers.py > /tmp/layers_old.py
    git show <rev>:vanderer_jax/nets/unet1d.py > /tmp/unet1d_old.py
    python benchmarks/nets_ab.py --old-layers /tmp/layers_old.py --rounds 20
    python benchmarks/nets_ab.py --old-unet /tmp/unet1d_old.py --rounds 20

The old code is swapped in by patching the module attributes the nets call (`layers.attend`,
`cdit.attend`, `cdit.attend_parts`; `policy.unet_from_config`) while each variant is traced;
each variant is compiled once.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from vanderer_jax import guidance, policy, pretrained  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402
from vanderer_jax.machine import cpu_steal_s, machine_name  # noqa: E402
from vanderer_jax.nets import cdit, layers  # noqa: E402

# (module the nets look the name up in, name) -> the old file's attribute of that name
_ATTENTION = ((layers, "attend"), (layers, "attend_parts"), (cdit, "attend"), (cdit, "attend_parts"))
_UNET = ((policy, "unet_from_config"),)


@contextlib.contextmanager
def patched(pairs):
    """[(where, name, value)]: the nets see these while this is active."""
    saved = [getattr(m, n) for m, n, _ in pairs]
    try:
        for m, n, v in pairs:
            setattr(m, n, v)
        yield
    finally:
        for (m, n, _), f in zip(pairs, saved):
            setattr(m, n, f)


def _load(path, name):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod  # flax's dataclass transform looks the module up
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--old-layers", default=None, help="path of an older nets/layers.py (its attention)")
    p.add_argument("--old-unet", default=None, help="path of an older nets/unet1d.py")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--random-weights", action="store_true",
                   help="random nets of the preset's sizes (default: the shipped weights; their "
                        "zero-initialised gates would make a fresh CDiT's attention irrelevant)")
    p.add_argument("--out", default=None, help="JSON path (default: none)")
    a = p.parse_args(argv)
    if not (a.old_layers or a.old_unet):
        raise SystemExit("give --old-layers and / or --old-unet")
    old = []
    for flag, path, pairs in (("--old-layers", a.old_layers, _ATTENTION), ("--old-unet", a.old_unet, _UNET)):
        if path is None:
            continue
        if not os.path.exists(path):
            raise SystemExit(f"{flag} {path}: no such file")
        mod = _load(path, f"old_{os.path.basename(path).removesuffix('.py')}")
        old += [(m, n, getattr(mod, n)) for m, n in pairs]

    cfg = get_preset(a.preset).replace(guidance={"variance_threshold": 0.0})
    if a.random_weights:
        params = pretrained.random_params(cfg, jax.random.key(0), "vanderer")
    else:
        params, cfg, _ = pretrained.load_params(cfg, "vanderer", town="town01")
    key = jax.random.key(0)
    s, n = cfg.vae.image_size, cfg.guidance.num_candidates
    frames = jax.random.randint(key, (cfg.policy.context_frames, s, s, 3), 0, 256).astype(jnp.uint8)
    latents = jax.jit(lambda p_, f: guidance.encode_frames(p_, cfg, f))(params, frames)
    # spread-out plans, as the policy's samples are
    wps = jnp.cumsum(jnp.abs(jax.random.normal(key, (n, cfg.policy.horizon, 2))) * jnp.array([2.0, 1.0]) - jnp.array([0.0, 0.5]), axis=1)
    mem = guidance.init_memory(params, cfg)
    step_frames = frames[-1]

    def wm(p_, z, w, k):
        return guidance.imagine_final_latents(p_, cfg, z, w, k)

    c_t = jax.jit(lambda p_, z: policy.encode_context(p_.policy, cfg.policy, z))(params, latents)
    chain = jax.random.normal(key, (cfg.policy.num_diffusion_steps, n, cfg.policy.horizon, 2))
    noise = jax.random.normal(key, (n, cfg.policy.action_dim))

    def dp(p_, c, x, ch):
        return guidance.noise_to_waypoints(p_, cfg, c, x, ch)

    step = guidance.make_guided_step(cfg)  # not donating: the same memory is passed every call
    # a memory with context and database: a few calls of the step itself
    for i in range(6):
        _, mem, _ = step(params, frames[i % len(frames)], mem, jax.random.fold_in(key, i))

    fns = {}
    args = {"wm": (params, latents, wps, key), "dp": (params, c_t, noise, chain),
            "step": (params, step_frames, mem, key)}
    for name, swap in (("old", old), ("new", [])):
        jax.clear_caches()  # jit's trace caches would hand the second variant the first one's jaxprs
        with patched(swap):
            fns[name, "wm"] = jax.jit(lambda *x: wm(*x)).lower(*args["wm"]).compile()
            fns[name, "dp"] = jax.jit(lambda *x: dp(*x)).lower(*args["dp"]).compile()
            fns[name, "step"] = guidance.make_guided_step(cfg).lower(*args["step"]).compile()
    outs = {k: jax.device_get(f(*args[k[1]])) for k, f in fns.items()}
    steal0 = cpu_steal_s()
    wall = {k: [] for k in fns}
    for r in range(a.rounds):
        order = list(fns) if r % 2 == 0 else list(fns)[::-1]
        for k in order:
            t0 = time.perf_counter()
            jax.block_until_ready(fns[k](*args[k[1]]))
            wall[k].append(1e3 * (time.perf_counter() - t0))
    steal = None if steal0 is None else cpu_steal_s() - steal0

    lat_diff = float(np.max(np.abs(outs["new", "wm"] - outs["old", "wm"])))
    lat_scale = float(np.max(np.abs(outs["old", "wm"])))
    nov_old, nov_new = (np.asarray(outs[v, "step"][2].novelty) for v in ("old", "new"))  # StepInfo
    print(f"device {machine_name()}, preset {a.preset}, {'random' if a.random_weights else 'shipped'} weights, "
          f"{a.rounds} rounds")
    summary = {}
    for part in ("wm", "dp", "step"):
        med = {v: float(np.median(wall[v, part])) for v in ("old", "new")}
        paired = float(np.median(np.asarray(wall["new", part]) / np.asarray(wall["old", part])))
        summary[part] = {"median_ms": med, "p90_ms": {v: float(np.percentile(wall[v, part], 90)) for v in ("old", "new")},
                         "paired_ratio": paired}
        print(f"  {part:5s} old median {med['old']:7.1f} ms  new {med['new']:7.1f} ms  paired ratio {paired:.3f}")
    print(f"  imagined latents: max |new - old| {lat_diff:.2e} (max |old| {lat_scale:.2f})")
    wp_diff = float(np.max(np.abs(outs["new", "dp"] - outs["old", "dp"])))
    print(f"  DP waypoints: max |new - old| {wp_diff:.2e} m (max |old| {float(np.max(np.abs(outs['old', 'dp']))):.1f} m)")
    nov_diff = float(np.max(np.abs(nov_new - nov_old)))
    rank_same = bool(np.array_equal(np.argsort(nov_old), np.argsort(nov_new)))
    print(f"  step novelty: max |new - old| {nov_diff:.2e} (max {float(np.max(np.abs(nov_old))):.3f}); "
          f"same ranking {rank_same}")
    if steal is not None:
        print(f"  CPU time stolen by the VM's host during the timed rounds: {steal:.1f} s")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"machine": machine_name(), "args": vars(a), "summary": summary, "latent_max_abs_diff": lat_diff, "waypoint_max_abs_diff_m": wp_diff,
                       "novelty_max_abs_diff": nov_diff, "same_ranking": rank_same,
                       "cpu_steal_s": steal, "wall_ms": {f"{k[0]}/{k[1]}": v for k, v in wall.items()}}, fh)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
