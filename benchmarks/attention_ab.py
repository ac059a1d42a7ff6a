"""A/B timing of the nets' attention: this checkout's `vanderer_jax.nets.layers.attend` /
`attend_parts` against those of an older copy of `layers.py`, in one process, calls interleaved
(order flipped every round), so that a noisy or throttled machine slows both alike. Times the
world-model rollout of one guided step and the whole guided step (cpu preset by default, shipped
weights), and checks that the two agree: max |new - old| of the imagined latents and of the
novelty scores, and whether the executed candidate is the same.

    git show <rev>:vanderer_jax/nets/layers.py > /tmp/layers_old.py
    python benchmarks/attention_ab.py --old /tmp/layers_old.py --rounds 20

The old functions are swapped in by patching the module attributes the nets call (`layers.attend`,
`cdit.attend`, `cdit.attend_parts`) while each variant is traced; each variant is compiled once.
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

from vanderer_jax import guidance, pretrained  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402
from vanderer_jax.machine import cpu_steal_s, machine_name  # noqa: E402
from vanderer_jax.nets import cdit, layers  # noqa: E402

_PATCHED = ((layers, "attend"), (layers, "attend_parts"), (cdit, "attend"), (cdit, "attend_parts"))


@contextlib.contextmanager
def attention_from(module):
    """The nets call `module`'s attend / attend_parts while this is active (None: this checkout's)."""
    saved = [getattr(m, n) for m, n in _PATCHED]
    try:
        if module is not None:
            for m, n in _PATCHED:
                setattr(m, n, getattr(module, n))
        yield
    finally:
        for (m, n), f in zip(_PATCHED, saved):
            setattr(m, n, f)


def _load(path):
    spec = importlib.util.spec_from_file_location("layers_old", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["layers_old"] = mod  # flax's dataclass transform looks the module up
    spec.loader.exec_module(mod)
    return mod


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--old", required=True, help="path of the older nets/layers.py")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--random-weights", action="store_true",
                   help="random nets of the preset's sizes (default: the shipped weights; their "
                        "zero-initialised gates would make a fresh CDiT's attention irrelevant)")
    p.add_argument("--out", default=None, help="JSON path (default: none)")
    a = p.parse_args(argv)
    if not os.path.exists(a.old):
        raise SystemExit(f"--old {a.old}: no such file")
    old = _load(a.old)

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

    step = guidance.make_guided_step(cfg)  # not donating: the same memory is passed every call
    # a memory with context and database: a few calls of the step itself
    for i in range(6):
        _, mem, _ = step(params, frames[i % len(frames)], mem, jax.random.fold_in(key, i))

    fns, outs = {}, {}
    for name, mod in (("old", old), ("new", None)):
        jax.clear_caches()  # jit's trace caches would hand the second variant the first one's jaxprs
        with attention_from(mod):
            fns[name, "wm"] = jax.jit(lambda *x: wm(*x)).lower(params, latents, wps, key).compile()
            fns[name, "step"] = guidance.make_guided_step(cfg).lower(params, step_frames, mem, key).compile()
    args = {"wm": (params, latents, wps, key), "step": (params, step_frames, mem, key)}
    for (name, part), f in fns.items():
        outs[name, part] = jax.device_get(f(*args[part]))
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
    so, sn = outs["old", "step"][2], outs["new", "step"][2]  # StepInfo
    info = {"novelty": (np.asarray(so.novelty), np.asarray(sn.novelty))}
    print(f"device {machine_name()}, preset {a.preset}, {'random' if a.random_weights else 'shipped'} weights, "
          f"{a.rounds} rounds")
    summary = {}
    for part in ("wm", "step"):
        med = {v: float(np.median(wall[v, part])) for v in ("old", "new")}
        paired = float(np.median(np.asarray(wall["new", part]) / np.asarray(wall["old", part])))
        summary[part] = {"median_ms": med, "p90_ms": {v: float(np.percentile(wall[v, part], 90)) for v in ("old", "new")},
                         "paired_ratio": paired}
        print(f"  {part:5s} old median {med['old']:7.1f} ms  new {med['new']:7.1f} ms  paired ratio {paired:.3f}")
    print(f"  imagined latents: max |new - old| {lat_diff:.2e} (max |old| {lat_scale:.2f})")
    nov_diff = float(np.max(np.abs(info["novelty"][0] - info["novelty"][1])))
    rank_same = bool(np.array_equal(np.argsort(info["novelty"][0]), np.argsort(info["novelty"][1])))
    print(f"  step novelty: max |new - old| {nov_diff:.2e} (max {float(np.max(np.abs(info['novelty'][0]))):.3f}); "
          f"same ranking {rank_same}")
    if steal is not None:
        print(f"  CPU time stolen by the VM's host during the timed rounds: {steal:.1f} s")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"machine": machine_name(), "args": vars(a), "summary": summary, "latent_max_abs_diff": lat_diff,
                       "novelty_max_abs_diff": nov_diff, "same_ranking": rank_same,
                       "cpu_steal_s": steal, "wall_ms": {f"{k[0]}/{k[1]}": v for k, v in wall.items()}}, fh)
        print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
