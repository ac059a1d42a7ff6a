"""Does the policy steer off the right-hand curb? (the mechanism test for the car's curb grinding)

In whole runs the policy drives into the right-hand curb and then slides along it for dozens of
calls, its body turned into the curb (docs/results.md, "What the car hits"). This asks the policy
directly: at straight open-road states of the rightmost lanes, the car is placed

- on the lane centre, or pressed against the curb (its collision stadium touching the sidewalk
  slab: offset = lane_width / 2 - 0.9 m - 1.2 m |sin yaw error|), and
- with its body turned `yaw` degrees right of the lane (0, 10, 20, 30: a sliding car's slip),

its three context views rendered at the poses 4.5 m apart behind it (the same offset and yaw, as
a car sliding along), and `--samples` plans are drawn (DDIM, the default sampler; the town's
fine-tune). For each plan: the lateral offset of its first two waypoints (5 m and 10 m ahead,
+ = right of the lane centre) against the car's own, and whether they run into the curb (the
car's stadium centred on them, with the plan's heading, overlaps the slab).

A policy that recovers plans back towards the centre from the curb (negative change, few plans
into the curb); one that keeps pressing plans right (positive change). `--weights` compares
folders (repeatable).

    python experiments/curb_recovery.py --states-per-town 20 --samples 16 --nomad
    python experiments/curb_recovery.py --weights vanderer_jax/weights --weights data/policy_new --tag new
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)

from _junctions import write_results  # noqa: E402

YAWS_DEG = (0.0, 10.0, 20.0, 30.0)
PLACEMENTS = ("centre", "curb")
CONTEXT_STEP_M = 4.5  # metres between context poses (the car drives ~3.5-5 m per call)
CLEAR_M = 25.0  # the state and its context poses this far from every junction disc
STRAIGHT_DEG = 5.0  # the lane turns less than this over +-CLEAR_M


def capsule():
    from vanderer_jax.env import towns

    return towns.CAR_WIDTH / 2, towns.CAR_LENGTH / 2 - towns.CAR_WIDTH / 2


def curb_offset(lane_width: float, yaw_deg: float) -> float:
    """Lateral offset (+ right) at which the car's stadium, turned `yaw_deg` right of the lane,
    touches the right curb (the slab's face lane_width / 2 right of the lane centre)."""
    r, half = capsule()
    return lane_width / 2 - r - half * abs(math.sin(math.radians(yaw_deg)))


def straight_points(town, n: int, seed: int) -> np.ndarray:
    """(n, 4) [x, y, tx, ty]: lane-centre points of rightmost lanes on straight open road, far
    enough from junctions for the context poses behind and the plan ahead."""
    from vanderer_jax.data.recovery import lane_points

    pts, tan, right = lane_points(town)
    nodes, radius = np.asarray(town.nodes, np.float64), np.asarray(town.node_radius, np.float64)
    d_node = np.linalg.norm(pts[:, None] - nodes[None], axis=-1)
    ok = right & np.all(d_node > radius + CLEAR_M, axis=1)
    # straight: the tangents +-CLEAR_M along the polyline (0.5 m points) agree within STRAIGHT_DEG
    k = int(CLEAR_M / 0.5)
    ahead, behind = np.roll(tan, -k, 0), np.roll(tan, k, 0)
    near = (np.linalg.norm(np.roll(pts, -k, 0) - pts, axis=1) < CLEAR_M + 1) & \
           (np.linalg.norm(np.roll(pts, k, 0) - pts, axis=1) < CLEAR_M + 1)
    cos = math.cos(math.radians(STRAIGHT_DEG))
    ok &= near & ((ahead * tan).sum(1) > cos) & ((behind * tan).sum(1) > cos)
    idx = np.flatnonzero(ok)
    if not len(idx):
        return np.zeros((0, 4))
    rng = np.random.default_rng([seed, 911])
    pick = rng.choice(idx, size=min(n, len(idx)), replace=False)
    return np.concatenate([pts[pick], tan[pick]], 1)


def state_poses(point: np.ndarray, offset: float, yaw_deg: float) -> np.ndarray:
    """(4, 3) world poses, oldest first: the car `offset` m right of the lane point, its body
    `yaw_deg` right of the lane, and the three context poses behind it along the lane."""
    x, y, tx, ty = point
    nx, ny = ty, -tx  # right normal
    lane_yaw = math.atan2(ty, tx)
    out = []
    for k in (3, 2, 1, 0):
        s = -k * CONTEXT_STEP_M
        out.append([x + s * tx + offset * nx, y + s * ty + offset * ny, lane_yaw - math.radians(yaw_deg)])
    return np.asarray(out, np.float32)


def plan_offsets(pose: np.ndarray, point: np.ndarray, wp: np.ndarray) -> np.ndarray:
    """Lateral offsets (+ right) of robot-frame waypoints (..., 2) of a car at `pose` from the
    straight lane through `point` [x, y, tx, ty]."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    wx = pose[0] + c * wp[..., 0] - s * wp[..., 1]
    wy = pose[1] + s * wp[..., 0] + c * wp[..., 1]
    x, y, tx, ty = point
    return (wx - x) * ty - (wy - y) * tx


def into_curb(offsets: np.ndarray, headings_deg: np.ndarray, lane_width: float) -> np.ndarray:
    """Whether the car's stadium at each waypoint offset, turned `headings_deg` right of the lane
    there, overlaps the right curb."""
    r, half = capsule()
    return offsets + r + half * np.abs(np.sin(np.radians(headings_deg))) > lane_width / 2


def build(cfg, env):
    import jax

    from vanderer_jax import guidance, policy

    pc = dataclasses.replace(cfg.policy, sampler="ddim")
    H = pc.horizon

    def sample(params, town_index, poses, key, n):
        frames = jax.vmap(lambda p: env.render_pose(town_index, p))(poses)
        c_t = policy.encode_context(params.policy, pc, guidance.encode_frames(params, cfg, frames))
        x_T = jax.random.normal(key, (n, H, 2))
        return policy.actions_to_waypoints(policy.denoise_actions(params.policy, pc, c_t, x_T, None), pc)

    return jax.jit(sample, static_argnums=(4,))


def build_nomad(cfg, env):
    """The NoMaD baseline's plans (its own DDPM sampler on raw frames, goal masked)."""
    import jax

    from vanderer_jax import guidance, policy

    nc = cfg.nomad

    def sample(params, town_index, poses, key, n):
        frames = jax.vmap(lambda p: env.render_pose(town_index, p))(poses)
        c_n = policy.encode_context_nomad(params.nomad, nc, frames[-nc.context_frames:])
        k1, k2 = jax.random.split(key)
        xn = jax.random.normal(k1, (n, nc.horizon * 2))
        chain = jax.random.normal(k2, (nc.num_diffusion_steps, n, nc.horizon, 2))
        return guidance.nomad_noise_to_waypoints(params, cfg, c_n, xn, chain)

    return jax.jit(sample, static_argnums=(4,))


def measure(args, weights_dir, town_names, points, env, base, strategy: str = "random"):
    """Rows per (town, state, placement, yaw) for one weights folder's policy (strategy "random":
    our DP, NoMaD*'s sampler; "nomad": the NoMaD baseline)."""
    import jax

    from vanderer_jax import pretrained
    from vanderer_jax.env import towns

    fn, rows = None, []
    for ti, town in enumerate(town_names):
        params, cfg, _ = pretrained.load_params(base.replace(guidance={"strategy": strategy}), strategy,
                                                town=town, weights_dir=weights_dir)
        fn = fn or (build(cfg, env) if strategy == "random" else build_nomad(cfg, env))
        width = float(towns.get_town(town).lane_width)
        for si, pt in enumerate(points[town]):
            for place in PLACEMENTS:
                for yaw in YAWS_DEG:
                    off0 = 0.0 if place == "centre" else curb_offset(width, yaw)
                    poses = state_poses(pt, off0, yaw)
                    key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), ti), si)
                    wp = np.asarray(fn(params, ti, poses, key, args.samples), np.float64)  # (n, H, 2)
                    pose = poses[-1].astype(np.float64)
                    off = plan_offsets(pose, pt, wp[:, :2])  # (n, 2): 5 m and 10 m ahead
                    # each waypoint's heading against the lane (+ right): from the car, then wp1 -> wp2
                    lane_yaw = math.atan2(pt[3], pt[2])
                    prev = np.concatenate([np.zeros((len(wp), 1, 2)), wp[:, :1]], 1)
                    seg = wp[:, :2] - prev
                    head = np.degrees(lane_yaw - (pose[2] + np.arctan2(seg[..., 1], seg[..., 0])))
                    head = (head + 180.0) % 360.0 - 180.0
                    rows.append({"town": town, "state": si, "place": place, "yaw_deg": yaw, "offset0": off0,
                                 "d_off_5m": (off[:, 0] - off0).tolist(), "d_off_10m": (off[:, 1] - off0).tolist(),
                                 "into_curb": into_curb(off, head, width).any(1).tolist()})
    return rows


def compact(row: dict) -> dict:
    """A row for the JSON: its plans' means, not every plan."""
    d10 = np.asarray(row["d_off_10m"])
    return {k: row[k] for k in ("town", "state", "place", "yaw_deg")} | {
        "offset0": round(float(row["offset0"]), 3), "d_off_5m": round(float(np.mean(row["d_off_5m"])), 3),
        "d_off_10m": round(float(d10.mean()), 3), "right_10m": round(float(np.mean(d10 > 0)), 3),
        "into_curb": round(float(np.mean(row["into_curb"])), 3), "plans": int(d10.size)}


def table(rows) -> list[str]:
    lines = ["| placement | body yaw right of lane (deg) | offset now (m) | change 5 m ahead (m) | change 10 m ahead "
             "(m) | plans heading further right (10 m) | plans into the curb |", "|---|---|---|---|---|---|---|"]
    for place in PLACEMENTS:
        for yaw in YAWS_DEG:
            rs = [r for r in rows if r["place"] == place and r["yaw_deg"] == yaw]
            if not rs:
                continue
            d5 = np.concatenate([r["d_off_5m"] for r in rs])
            d10 = np.concatenate([r["d_off_10m"] for r in rs])
            cur = np.concatenate([r["into_curb"] for r in rs])
            lines.append(f"| {place} | {yaw:.0f} | {np.mean([r['offset0'] for r in rs]):+.2f} | {d5.mean():+.2f} "
                         f"| {d10.mean():+.2f} | {np.mean(d10 > 0):.2f} | {cur.mean():.2f} |")
    return lines


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--states-per-town", type=int, default=20)
    p.add_argument("--samples", type=int, default=16, help="plans per state")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", action="append", default=[], metavar="DIR",
                   help="weights folder (repeatable; default: the shipped ones)")
    p.add_argument("--nomad", action="store_true", help="also the NoMaD baseline of the first weights folder")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(HERE, "results", "curb_recovery"))
    args = p.parse_args(argv)
    if args.states_per_town < 1 or args.samples < 1:
        raise SystemExit("--states-per-town and --samples must be >= 1")
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env, towns

    enable_compilation_cache()
    t0 = time.time()
    town_names = [t for t in args.towns.split(",") if t]
    unknown = [t for t in town_names if t not in towns.TOWN_NAMES]
    if unknown:
        raise SystemExit(f"--towns: unknown {unknown}; choose from {list(towns.TOWN_NAMES)}")
    base = get_preset(args.preset)
    env = make_env(tuple(town_names), base.env)
    points = {t: straight_points(towns.get_town(t), args.states_per_town, args.seed) for t in town_names}
    weights = args.weights or [None]
    lines = [f"# Does the policy steer off the right-hand curb? ({args.preset} preset)", "",
             f"`python experiments/curb_recovery.py --states-per-town {args.states_per_town} --samples {args.samples}"
             + "".join(f" --weights {w}" for w in args.weights) + (" --nomad" if args.nomad else "")
             + (f" --tag {args.tag}" if args.tag else "") + "`: "
             f"{sum(len(v) for v in points.values())} straight open-road states of rightmost lanes "
             f"({', '.join(f'{t} {len(v)}' for t, v in points.items())}), {args.samples} DDIM plans each, "
             "the context views rendered 4.5 m apart behind the car with its offset and yaw. Offsets: + = right "
             "of the lane centre; 'curb' = the car's stadium touching the right curb.", ""]
    result = {"args": vars(args), "policies": {}}
    for w in weights:
        rows = measure(args, w, town_names, points, env, base)
        name = w or "shipped (vanderer_jax/weights)"
        lines += [f"## {name}", ""] + table(rows) + [""]
        result["policies"][name] = [compact(r) for r in rows]
    if args.nomad:
        rows = measure(args, weights[0], town_names, points, env, base, strategy="nomad")
        name = f"NoMaD ({weights[0] or 'vanderer_jax/weights'}, DDPM)"
        lines += [f"## {name}", ""] + table(rows) + [""]
        result["policies"][name] = [compact(r) for r in rows]
    result["seconds"] = time.time() - t0
    lines.append(f"Wall time {result['seconds']:.0f} s.")
    write_results(args.out + f"_{args.preset}" + (f"_{args.tag}" if args.tag else ""), result, "\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
