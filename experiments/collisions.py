"""What does the car hit? Every collision onset of the policy driving, classified.

Drives `--method` (default `random` = NoMaD*, the policy alone) from the same start poses and
keys as a sweep's seeds (`sweep.seed_keys`), `--calls` policy calls in every town, and keeps the
environment's own record of every simulation step: the exact pose and whether a collision began
there (`State.info["substep_pose"]`, `["substep_onset"]`; the env's latch, so a car grinding along
a curb is one onset). Each onset is classified by

- **what** was hit: the collision box nearest to overlapping the car's footprint at that pose
  (`env.env._rect_gaps`), by kind: a road-side curb, a junction corner curb (a curb piece within
  the junction's radius + 4 m of its node), a building, a tree trunk, a kiosk / statue / billboard;
- **where**: in a junction (the car within its radius + 6 m of a node) or on a road;
- **how the car was moving** over that call: a left or right turn (heading change > 20 degrees)
  or straight;
- **whose fault**: the plan's (the car's footprint placed along the executed part of the plan,
  every 0.5 m with the plan's heading, overlaps the box that was hit) or the tracking's (the plan
  is clear of it and the car is not: controller, dynamics, the corner cut between waypoints).

    python experiments/collisions.py --method random --seeds 0,1,2 --calls 300
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from collections import Counter

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TURN_DEG = 20.0
JUNCTION_MARGIN_M = 6.0
CORNER_MARGIN_M = 4.0
PLAN_STEP_M = 0.5


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--method", default="random", help="guidance strategy (random = NoMaD*, the policy alone)")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--seeds", default="0,1,2")
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--override", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="config override, e.g. env.exec_waypoints=3 (repeatable)")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(HERE, "results", "collisions"))
    return p.parse_args(argv)


def box_gaps_fn():
    import jax

    from vanderer_jax.env.env import _rect_gaps

    return jax.jit(jax.vmap(_rect_gaps, in_axes=(0, None, None)))


def plan_poses(start_pose, plan_robot, n_exec: int) -> np.ndarray:
    """Footprint poses along the executed part of the plan (from the car), every PLAN_STEP_M."""
    pts = np.concatenate([[start_pose[:2]], J.robot_to_world(start_pose, np.asarray(plan_robot[:n_exec], np.float64))])
    out = []
    for a, b in zip(pts[:-1], pts[1:]):
        d = b - a
        L = float(np.hypot(*d))
        if L < 1e-6:
            continue
        yaw = math.atan2(d[1], d[0])
        for t in np.arange(0.0, L, PLAN_STEP_M):
            q = a + d * (t / L)
            out.append([q[0], q[1], yaw])
    out.append([pts[-1][0], pts[-1][1], out[-1][2] if out else start_pose[2]])
    return np.asarray(out, np.float32)



def drive_fn(cfg, env, num_calls: int):
    """jit(vmap) over seeds: per call the start pose and the executed plan, and per simulation
    step the pose and the collision onset flag."""
    import jax

    from vanderer_jax import guidance

    def one(params, reset_key, key):
        state = env.reset(reset_key)
        memory = guidance.init_memory(params, cfg)

        def call(carry, k):
            state, memory = carry
            wp, memory, _ = guidance.guided_step(params, cfg, state.obs["rgb"], memory, k)
            new = env.step(state, wp)
            return (new, memory), (state.info["pose"], wp, new.info["substep_pose"], new.info["substep_onset"])

        (state, _), rec = jax.lax.scan(call, (state, memory), jax.random.split(key, num_calls))
        return state.metrics, rec

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def classify(town, start_poses, plans, sub_poses, sub_onsets, gaps_fn, car_half, n_exec):
    """One row per onset of one run: (calls, 3), (calls, H, 2), (calls, S, 3), (calls, S) in."""
    from vanderer_jax.env import towns as T

    boxes = np.asarray(town.collision_boxes, np.float32)
    kind = np.asarray(town.box_kind)[np.asarray(town.collision_source)]
    nodes = np.asarray(town.nodes, np.float64)
    radius = np.asarray(town.node_radius, np.float64)
    names = {T.KIND_BUILDING: "building", T.KIND_TRUNK: "tree trunk", T.KIND_KIOSK: "kiosk",
             T.KIND_STATUE: "statue", T.KIND_BILLBOARD: "billboard", T.KIND_TOWER: "tower"}
    rows = []
    for c, s in zip(*np.nonzero(sub_onsets)):
        pose = np.asarray(sub_poses[c, s], np.float32)
        b = int(np.argmin(np.asarray(gaps_fn(pose[None], car_half, boxes))[0]))
        k = int(kind[b])
        if k == T.KIND_SIDEWALK:
            near = (np.hypot(*(nodes - boxes[b, :2]).T) < radius + CORNER_MARGIN_M).any()
            what = "corner curb" if near else "road-side curb"
        else:
            what = names.get(k, f"kind {k}")
        dn = np.hypot(*(nodes - pose[:2]).T)
        j = int(np.argmin(dn))
        where = "junction" if dn[j] < radius[j] + JUNCTION_MARGIN_M else "road"
        y0, y1 = float(start_poses[c, 2]), float(sub_poses[c, -1, 2])
        turn = math.degrees(math.atan2(math.sin(y1 - y0), math.cos(y1 - y0)))
        motion = "left turn" if turn > TURN_DEG else ("right turn" if turn < -TURN_DEG else "straight")
        pp = plan_poses(np.asarray(start_poses[c], np.float64), np.asarray(plans[c], np.float64), n_exec)
        g = np.asarray(gaps_fn(pp, car_half, boxes[b:b + 1]))[:, 0]
        rows.append({"call": int(c), "substep": int(s), "what": what, "where": where, "motion": motion,
                     "turn_deg": round(turn, 1), "fault": "plan" if (g < 0).any() else "tracking",
                     "xy": np.round(pose[:2].astype(np.float64), 2).tolist()})
    return rows


def markdown(rows, per_run, args, info) -> str:
    calls = sum(r["calls"] for r in per_run)
    pf = np.mean([r["pf_percent"] for r in per_run]) if per_run else float("nan")
    lines = [f"# Collision onsets: `{args.method}`, {args.preset} preset{', ' + args.tag if args.tag else ''}", "",
             f"{len(per_run)} runs (towns {args.towns}; seeds {args.seeds}) x {args.calls} policy calls = {calls} "
             f"calls; {len(rows)} collision onsets; PF {pf:.2f} % (mean over runs). Overrides: "
             f"{', '.join(args.override) or 'none'}. Wall time {info['seconds']:.0f} s.", ""]

    def table(title, key):
        cnt = Counter(r[key] for r in rows)
        lines.extend([f"| {title} | onsets | share |", "|---|---|---|"])
        for k, v in cnt.most_common():
            lines.append(f"| {k} | {v} | {v / max(len(rows), 1):.2f} |")
        lines.append("")

    table("what was hit", "what")
    table("where", "where")
    table("the call's motion", "motion")
    table("whose fault (plan: the plan itself overlaps the box; tracking: the plan is clear of it)", "fault")
    combo = Counter((r["what"], r["where"], r["motion"], r["fault"]) for r in rows)
    lines.extend(["| what | where | motion | fault | onsets |", "|---|---|---|---|---|"])
    for (w, wh, m, f), v in combo.most_common(12):
        lines.append(f"| {w} | {wh} | {m} | {f} | {v} |")
    lines.extend(["", "| town | runs | PF % per run | onsets |", "|---|---|---|---|"])
    for t in sorted({r["town"] for r in per_run}):
        rs = [r for r in per_run if r["town"] == t]
        pfs = ", ".join(f"{r['pf_percent']:.2f}" for r in rs)
        lines.append(f"| {t} | {len(rs)} | {pfs} | {sum(r['onsets'] for r in rs)} |")
    return "\n".join(lines) + "\n"


def parse_override(cfg, spec: str):
    import ast

    key, _, val = spec.partition("=")
    sec, _, field = key.partition(".")
    if not field or not val:
        raise SystemExit(f"--override {spec!r}: expected SECTION.FIELD=VALUE")
    try:
        v = ast.literal_eval(val)
    except (ValueError, SyntaxError):
        v = val
    return cfg.replace(**{sec: {field: v}})


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from vanderer_jax import pretrained
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env, towns
    from vanderer_jax.sweep import seed_keys

    if args.calls < 1:
        raise SystemExit("--calls must be >= 1")
    t0 = time.time()
    seeds = [int(s) for s in args.seeds.split(",") if s]
    town_names = [t for t in args.towns.split(",") if t]
    gaps_fn = box_gaps_fn()
    rows, per_run = [], []
    for town_name in tqdm(town_names, desc="collisions", unit="town"):
        cfg = get_preset(args.preset).replace(guidance={"strategy": args.method}, env={"town": town_name})
        for o in args.override:
            cfg = parse_override(cfg, o)
        params, cfg, _ = pretrained.load_params(cfg, args.method, town=town_name, weights_dir=args.weights)
        env = make_env(town_name, cfg.env)
        rk, pk = zip(*(seed_keys(s) for s in seeds))
        metrics, rec = jax.device_get(drive_fn(cfg, env, args.calls)(params, jnp.stack(rk), jnp.stack(pk)))
        town = towns.get_town(town_name)
        for i, seed in enumerate(seeds):
            r = classify(town, rec[0][i], rec[1][i], rec[2][i], rec[3][i], gaps_fn, env._car_half,
                         cfg.env.exec_waypoints)
            for x in r:
                x.update(town=town_name, seed=seed)
            rows += r
            per_run.append({"town": town_name, "seed": seed, "calls": args.calls, "onsets": len(r),
                            "collisions": int(metrics["collisions"][i]), "pf_percent": float(metrics["pf_percent"][i])})
            # the env's own count: every onset it recorded is classified here
            assert len(r) == int(metrics["collisions"][i]), (len(r), metrics["collisions"][i])
    info = {"seconds": time.time() - t0}
    stem = f"{args.out}_{args.method}_{args.preset}" + (f"_{args.tag}" if args.tag else "")
    os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
    text = markdown(rows, per_run, args, info)
    with open(stem + ".md", "w") as fh:
        fh.write(text)
    with open(stem + ".json", "w") as fh:
        json.dump({"args": vars(args), "info": info, "runs": per_run, "onsets": rows}, fh, indent=1)
    print(text)
    print(f"wrote {stem}.md and {stem}.json")


if __name__ == "__main__":
    main()
