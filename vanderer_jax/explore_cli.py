"""`vanderer explore`: run one exploration with the shipped weights and write a run folder.

Writes metrics.json (area_m2, path_length_m, apl_m, pf_percent, policy_calls, seconds per call),
trajectory.npz (positions at every simulation step), map.png (top-down map: red path, green start
star, blue end star) and, with --video, video.mp4 (ego view beside the map).

Compiled programs persist across runs: `vanderer` turns on JAX's persistent compilation cache
(`cli.enable_compilation_cache`: directory $VANDERER_JAX_CACHE, default ~/.cache/vanderer_jax/xla),
so a second run of the same preset and method loads the guided step instead of compiling it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from vanderer_jax.config import STRATEGIES, cost_spec, get_preset, parse_cost_spec
from vanderer_jax.atomic import atomic_write_json
from vanderer_jax.machine import machine_name

METHOD_ALIASES = {"nomad_star": "random", "dp_rnd": "rnd", "no_guidance": "greedy"}


def add_arguments(p):
    p.add_argument("--town", default="town01", help="town01 ... town05")
    p.add_argument("--method", default="vanderer",
                   help=f"guidance strategy: {', '.join(STRATEGIES)} (aliases: {', '.join(METHOD_ALIASES)})")
    p.add_argument("--calls", type=int, default=300, help="policy calls (20 simulation steps each)")
    p.add_argument("--seed", type=int, default=0, help="start pose and sampling seed")
    p.add_argument("--preset", default="cpu", help="paper | cpu | cpu_fast | tiny")
    p.add_argument("--cost", default=None,
                   help="VCM cost override COST[+DESCRIPTOR]: paper | match_fraction | unmatched_far | aligned_l2, "
                        "optionally +neighbourhood | +position (bare COST: per-patch descriptor; 'paper' is the "
                        "literal cost; default unmatched_far+neighbourhood)")
    p.add_argument("--out", required=True, help="run folder to create")
    p.add_argument("--weights", default=None, help="folder of weights (default: the shipped ones)")
    p.add_argument("--random-init", action="store_true",
                   help="use randomly initialised nets (smoke tests only: NOT a trained agent)")
    p.add_argument("--video", action="store_true", help="also write video.mp4 (ego view beside the map)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true")


def git_commit() -> str:
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"


def check_out_dir(out: str, overwrite: bool) -> None:
    if os.path.exists(out) and os.listdir(out):
        if not overwrite:
            raise ValueError(f"output folder {out!r} already holds a run; pass --overwrite to replace it")


def run(args) -> int:
    method = METHOD_ALIASES.get(args.method, args.method)
    if method not in STRATEGIES:
        raise ValueError(f"unknown method {args.method!r}; choose one of {', '.join(STRATEGIES)}")
    from vanderer_jax.env import towns

    if args.town not in towns.TOWN_NAMES:
        raise ValueError(f"unknown town {args.town!r}; choose one of {', '.join(towns.TOWN_NAMES)}")
    if args.calls < 1:
        raise ValueError("--calls must be >= 1")
    check_out_dir(args.out, args.overwrite)

    import jax
    import numpy as np

    if not jax.config.jax_compilation_cache_dir:  # run() called without `vanderer`'s main
        from vanderer_jax.cli import enable_compilation_cache

        enable_compilation_cache()
    from vanderer_jax import explore, pretrained
    from vanderer_jax.env import make_env
    from vanderer_jax.env import maps

    cfg = get_preset(args.preset)
    g = {"strategy": method}
    if args.cost:
        g.update(parse_cost_spec(args.cost))
    cfg = cfg.replace(guidance=g, env={"town": args.town})
    if args.random_init:
        params = pretrained.random_params(cfg, jax.random.key(args.seed), method)
        weights_note = "random-init"
    else:
        params, cfg, manifests = pretrained.load_params(cfg, method, town=args.town, weights_dir=args.weights)
        weights_note = {k: v.get("sha256", "?")[:16] for k, v in manifests.items()}
    env = make_env(args.town, cfg.env)
    key = jax.random.key(args.seed)
    t0 = time.perf_counter()
    state, trace, timing, video = explore.explore(params, cfg, env, key, args.calls,
                                                  progress=not args.no_progress,
                                                  record_frames=args.video)
    wall = time.perf_counter() - t0
    metrics = explore.summarize(state, trace)
    metrics.update(timing)
    metrics.update({
        "town": args.town, "method": method, "seed": args.seed, "preset": cfg.name,
        "cost": cost_spec(cfg.guidance), "wall_s": wall, "weights": weights_note,
        "git_commit": git_commit(), "machine": machine_name(),
        # `vanderer` (cli.main) enables JAX's persistent compilation cache (VANDERER_JAX_CACHE,
        # default ~/.cache/vanderer_jax/xla): with a warm cache first_policy_call_s is a cache load
        "compilation_cache_dir": jax.config.jax_compilation_cache_dir,
    })
    os.makedirs(args.out, exist_ok=True)
    positions = np.asarray(trace.positions).reshape(-1, 2)
    start = np.asarray(trace.start_pose)
    positions = np.concatenate([start[None, :2], positions], axis=0)
    np.savez_compressed(os.path.join(args.out, "trajectory.npz"), positions=positions,
                        poses=np.asarray(trace.poses), waypoints=np.asarray(trace.waypoints),
                        guided=np.asarray(trace.guided), in_collision=np.asarray(trace.in_collision))
    from vanderer_jax.atomic import atomic_write_bytes
    from vanderer_jax.sweep import decisions_npz

    one = jax.tree.map(lambda x: np.asarray(x)[None], trace)  # decisions_npz reads run i of a batch
    atomic_write_bytes(os.path.join(args.out, "decisions.npz"), decisions_npz(one, 0))
    town = towns.get_town(args.town)
    img = maps.draw_map(town, path=positions, start=positions[0], end=positions[-1])
    maps.save_png(img, os.path.join(args.out, "map.png"))
    if args.video:
        write_video(os.path.join(args.out, "video.mp4"), video, town, positions, cfg)
    atomic_write_json(os.path.join(args.out, "metrics.json"), metrics, indent=2, sort_keys=False)
    print(json.dumps({k: metrics[k] for k in ("area_m2", "path_length_m", "apl_m", "pf_percent",
                                               "policy_calls", "policy_call_s_median")}, indent=2))
    print(f"wrote {args.out}/metrics.json, trajectory.npz, decisions.npz, map.png" + (", video.mp4" if args.video else ""))
    return 0


def write_video(path, frames, town, positions, cfg, fps=8):
    """Ego view (upscaled) beside the top-down map with the path so far."""
    import cv2
    import numpy as np

    from vanderer_jax.env import maps

    sub = cfg.env.substeps
    side = 400
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * side, side))
    for i, rgb in enumerate(frames):
        upto = positions[: 1 + (i + 1) * sub]
        m = maps.draw_map(town, path=upto, start=positions[0], end=upto[-1], size_px=side)
        ego = cv2.resize(np.asarray(rgb), (side, side), interpolation=cv2.INTER_NEAREST)
        frame = np.concatenate([ego, cv2.resize(m, (side, side))], axis=1)
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


if __name__ == "__main__":
    from vanderer_jax.cli import main

    sys.exit(main(["explore", *sys.argv[1:]]))
