"""What do a data folder's policy labels teach about the lane offset? (numpy over collected drives)

For every label window (the current frame and the next 8 policy calls of one drive) whose poses
lie on the open road (data/recovery.py: a same-direction lane within 3 m, away from junction
discs), the lateral offset from the lane centre now (o_0) and at each future waypoint (o_k):
the slope of o_k on o_0 (how much of the offset the label keeps k calls ahead), the residual std
(the drift a policy learns to sample) and the mean |o_k| / |o_0| where |o_0| > 0.3 m. With
`--recovery-length M` the same for the recovery labels the trainer would use instead.

With `--weights DIR` (repeatable) the same table for what a trained policy (DIR/policy.msgpack, its
own sampler, one plan per window from the same seeded noise) proposes on the held-out drives of the
data: whether it learned to steer back to the lane centre (slopes near the recovery labels') or to
keep the offset it is at (slopes near 1), and its mean offset (its bias) k calls ahead.

    python experiments/label_drift.py --data data/cpu_collect_n0.3 --recovery-length 5
    python experiments/label_drift.py --data data/cpu_collect_n0.3 --split val \
        --weights vanderer_jax/weights --weights data/policy_new
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from _junctions import write_results  # noqa: E402
from vanderer_jax.data import dataset as ds  # noqa: E402
from vanderer_jax.data import recovery  # noqa: E402
from vanderer_jax.env import towns  # noqa: E402

HORIZON = 8
FAR_M = 0.3


def window_offsets(d: ds.ExpertData, futures: np.ndarray, context_frames: int = 1) -> np.ndarray:
    """(W, H+1) lane offsets of the label windows (with `context_frames` frames of context) that
    lie wholly on the open road."""
    idx = ds.window_index(d.drive, d.step, context_frames, HORIZON)
    out = []
    for tid, name in enumerate(d.town_names):
        sel = idx[d.town[idx] == tid]
        if not len(sel):
            continue
        town = towns.get_town(name)
        w = futures[sel].reshape(-1, 3).astype(np.float64)
        ok, off, _ = recovery.open_road_offsets(w, town)
        ok, off = ok.reshape(len(sel), HORIZON + 1), off.reshape(len(sel), HORIZON + 1)
        out.append(off[ok.all(1)])
    return np.concatenate(out)


def table(off: np.ndarray) -> list[str]:
    o0 = off[:, 0]
    far = np.abs(o0) > FAR_M
    lines = ["| calls ahead k | slope of o_k on o_0 | residual std (m) | mean abs(o_k) / abs(o_0), abs(o_0) > 0.3 m "
             "| mean o_k (m) |", "|---|---|---|---|---|"]
    x = o0 - o0.mean()
    for k in range(1, HORIZON + 1):
        y = off[:, k]
        slope = float((x * (y - y.mean())).sum() / (x * x).sum())
        res = y - y.mean() - slope * x
        lines.append(f"| {k} | {slope:.3f} | {res.std():.3f} | {np.abs(y[far]).mean() / np.abs(o0[far]).mean():.3f} "
                     f"| {y.mean():+.3f} |")
    return lines


def plan_world_poses(pose0: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """Current poses (B, 3) and plans (B, H, 2) in their robot frames (x forward, y left) -> world
    poses (B, H+1, 3): the current pose, then each waypoint heading along its step."""
    pose0 = np.asarray(pose0, np.float64)
    wp = np.asarray(waypoints, np.float64)
    c, s = np.cos(pose0[:, 2])[:, None], np.sin(pose0[:, 2])[:, None]
    px = np.concatenate([pose0[:, :1], pose0[:, :1] + c * wp[..., 0] - s * wp[..., 1]], 1)
    py = np.concatenate([pose0[:, 1:2], pose0[:, 1:2] + s * wp[..., 0] + c * wp[..., 1]], 1)
    head = np.concatenate([pose0[:, 2:], np.arctan2(np.diff(py, axis=1), np.diff(px, axis=1))], 1)
    return np.stack([px, py, head], -1)


def policy_windows(d: ds.ExpertData, latents: np.ndarray, weights_dir: str, seed: int = 0,
                   chunk: int = 256) -> tuple[np.ndarray, dict]:
    """(N, H+1, 3) poses: for every frame with a full context, the current pose and the policy's
    plan from it (its waypoints in the world, each heading along its step); other frames keep the
    driven poses (no open-road window is built from them: `window_offsets` reads the window index)."""
    import jax

    from vanderer_jax import policy, pretrained
    from vanderer_jax import weights as W
    from vanderer_jax.config import get_preset
    from vanderer_jax.train import trainers as tr

    cfg = get_preset("cpu").policy
    params, man = W.load_weights("policy", pretrained.param_templates(get_preset("cpu"), "random").policy,
                                 weights_dir=weights_dir)
    params = tr.cast_floats(params, "float32")
    idx = ds.window_index(d.drive, d.step, cfg.context_frames, HORIZON)
    offs = np.arange(-(cfg.context_frames - 1), 1)

    @jax.jit
    def plans(p, ctx, noise, keys):
        return jax.vmap(lambda c, n, k: policy.sample_actions(p, cfg, c, n[None], k)[0])(ctx, noise, keys)

    n = len(d)
    out = d.poses[np.minimum(np.arange(n)[:, None] + np.arange(HORIZON + 1)[None], n - 1)].astype(np.float64)
    key = jax.random.PRNGKey(seed)
    for a in range(0, idx.size, chunk):
        i = np.resize(idx[a:a + chunk], chunk)  # one compiled shape; the repeats are dropped
        k = jax.random.fold_in(key, a)
        noise = jax.random.normal(k, (chunk, cfg.horizon, 2))
        wp = np.asarray(plans(params, latents[i[:, None] + offs], noise, jax.random.split(k, chunk)), np.float64)
        m = min(chunk, idx.size - a)
        out[i[:m]] = plan_world_poses(d.poses[i[:m]], wp[:m])
    return out, {"sha256": man.get("sha256"), "steps": man.get("steps"), "sampler": cfg.sampler,
                 "recovery_length_m": man.get("recovery_length_m"), "frozen_context": man.get("frozen_context")}


def split_latents(data_dir: str, d: ds.ExpertData, split: str, weights_dir: str) -> np.ndarray:
    """The split's latents by the weights folder's VAE: cpu_train's cache beside the data if it is
    there, else encoded now."""
    import jax

    from vanderer_jax import pretrained
    from vanderer_jax import weights as W
    from vanderer_jax.config import get_preset
    from vanderer_jax.train import trainers as tr
    import dataclasses

    preset = get_preset("cpu")
    vae, vm = W.load_weights("vae", pretrained.param_templates(preset, "random").vae, weights_dir=weights_dir)
    m = ds.read_manifest(data_dir)
    cache = os.path.join(data_dir, f"latents_{vm.get('sha256', 'vae')[:12]}_{str(m.get('content_hash'))[:12]}.npz")
    if os.path.exists(cache):
        with np.load(cache) as z:
            lat = z[split]
        if len(lat) == len(d):
            return lat
    vcfg = dataclasses.replace(preset.vae, scale_factor=float(vm["scale_factor"]))
    return ds.encode_latents(jax.tree.map(np.asarray, tr.cast_floats(vae, "float32")), vcfg, d.frames, chunk=128)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a collected data folder (vanderer collect / cpu_train)")
    p.add_argument("--split", default="all", choices=("all", "train", "val"))
    p.add_argument("--recovery-length", type=float, default=0.0, metavar="M")
    p.add_argument("--weights", action="append", default=[], metavar="DIR",
                   help="also what DIR's policy proposes on the split's windows (repeatable; --split train or val)")
    p.add_argument("--seed", type=int, default=0, help="the policy's initial noise")
    p.add_argument("--out", default=None, help="results path without extension (default experiments/results/label_drift_<folder>)")
    args = p.parse_args(argv)
    if args.weights and args.split == "all":
        p.error("--weights needs --split train or val (the latents are cached per split)")
    d = ds.load_expert_data(args.data, split=args.split)
    n = len(d)
    driven = d.poses[np.minimum(np.arange(n)[:, None] + np.arange(HORIZON + 1)[None], n - 1)]
    folder = os.path.basename(os.path.normpath(args.data))
    lines = [f"# What the labels of `{folder}` teach about the lane offset", "",
             f"`python experiments/label_drift.py --data {args.data}"
             + (f" --split {args.split}" if args.split != "all" else "")
             + (f" --recovery-length {args.recovery_length:g}" if args.recovery_length else "")
             + "".join(f" --weights {w}" for w in args.weights) + "`; "
             f"{n} frames ({args.split}); label windows of {HORIZON} calls that lie wholly on the open road.", ""]
    off = window_offsets(d, driven)
    lines += [f"## The driven poses ({len(off)} windows, std of o_0 {off[:, 0].std():.3f} m)", ""] + table(off) + [""]
    result = {"frames": n, "driven_windows": int(len(off))}
    if args.recovery_length:
        fut, rel = recovery.recovery_futures(d.poses, d.drive, d.step, d.town, d.town_names, HORIZON,
                                             args.recovery_length)
        off = window_offsets(d, fut)
        lines += [f"## Recovery labels, length {args.recovery_length:g} m ({len(off)} windows; "
                  f"{rel.mean():.1%} of all frames' windows relabelled)", ""] + table(off) + [""]
        result["relabelled_share"] = float(rel.mean())
    lat = None
    for w in args.weights:
        lat = split_latents(args.data, d, args.split, w) if lat is None else lat  # one VAE for all
        fut, info = policy_windows(d, lat, w, args.seed)
        off = window_offsets(d, fut, context_frames=4)
        lines += [f"## The plans of the policy in `{w}` ({len(off)} windows; sha {str(info['sha256'])[:12]}, "
                  f"{info['steps']} steps, recovery length {info['recovery_length_m']}, frozen context "
                  f"{bool(info['frozen_context'])}, {info['sampler']} sampler, one plan per window)", ""]
        lines += table(off) + [""]
        result.setdefault("policies", {})[w] = {**info, "windows": int(len(off))}
    out = args.out or os.path.join(HERE, "results", f"label_drift_{folder.removeprefix('cpu_collect_')}"
                                                  + ("_policies" if args.weights else ""))
    write_results(out, result, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
