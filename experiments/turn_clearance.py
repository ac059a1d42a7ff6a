"""How much room the expert's clean routes leave to the curbs, by exit class (no nets).

At the junction-approach states of `junction_exits.py` (the car on a lane's centre 15-30 m before
a junction with >= 2 exits), the expert's clean lane-centre route through each exit is tested
against the town's curb (sidewalk) boxes with the car's footprint, two ways:

- *plan*: the 8 waypoints 5 m apart that the policy is trained to output, joined by straight
  segments, the footprint every 0.5 m (`collisions.plan_poses`): how `junction_exits.py` scores a
  plan's curb clips;
- *route*: the dense route itself (0.5 m), each pose with the route's heading.

The gap is the smallest signed distance (m) between the footprint and a curb along the first
40 m; < 0 overlaps. A policy's plan that strays from the expert's by more than this gap clips a
curb. `--arc-scales` evaluates other junction-arc shapes (`towns.route_polyline`'s
`arc_tangent_scale`; 0.9 is the one the data were collected with), `--lane-offsets` an expert
that keeps that many metres left of the lane centre (`ExpertConfig.lane_offset_m`: the car and
its route moved left together).

    python experiments/turn_clearance.py --arc-scales 0.9,1.2,1.5
    python experiments/turn_clearance.py --arc-scales 1.5 --lane-offsets 0,0.2,0.4 --out experiments/results/turn_clearance_offsets.md
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import _junctions as J  # noqa: E402
import junction_exits as JE  # noqa: E402

CLASSES = ("left", "straight", "right")
ROUTE_M = 40.0  # the plan's reach (8 waypoints x 5 m)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--states-per-town", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--arc-scales", default="0.9", help="comma-separated junction-arc tangent scales")
    p.add_argument("--lane-offsets", default="0", help="comma-separated expert lane offsets (m, + = left)")
    p.add_argument("--out", default="experiments/results/turn_clearance.md")
    return p.parse_args(argv)


def offset_route(state: J.ApproachState, e: int, arc_scale: float, offset: float) -> np.ndarray:
    """(n, 2) the clean route through exit e every 0.5 m from the car's projection, moved
    `offset` m to the left of travel (the expert's `lane_offset_m`)."""
    from vanderer_jax.data import expert

    pl = JE.exit_route(state, e, arc_scale)
    return expert.shift_sideways(pl, np.full(len(pl), -float(offset))) if offset else pl


def route_poses(route: np.ndarray) -> np.ndarray:
    """(n, 3) float32 poses every 0.5 m along `route` (n, 2), ROUTE_M long, each with the route's
    heading."""
    pl = route[: int(ROUTE_M / 0.5) + 1]
    d = np.gradient(pl, axis=0)
    return np.concatenate([pl, np.arctan2(d[:, 1], d[:, 0])[:, None]], 1).astype(np.float32)


def side_gaps(gaps_fn, poses, car_half, boxes) -> dict:
    """The smallest gap to a box on the car's left and on its right (m; inf where none is)."""
    from collisions import left_of

    g = np.asarray(gaps_fn(poses, car_half, boxes), np.float64)  # (poses, boxes)
    left = left_of(poses, boxes)
    return {"left": float(np.min(g, initial=np.inf, where=left)),
            "right": float(np.min(g, initial=np.inf, where=~left))}


def measure(states, arc_scale, gaps_fn, car_half, offset: float = 0.0):
    from collisions import plan_poses

    rows = []
    for town, sts in states.items():
        boxes = JE.curb_boxes(town)
        for st in sts:
            near = boxes[np.hypot(*(boxes[:, :2] - np.asarray(st.pose[:2])).T) < 60.0]
            yaw = float(st.pose[2])
            # the car where the expert keeps it: `offset` m left of the lane centre
            pose = np.asarray(st.pose, np.float64) + float(offset) * np.array([-np.sin(yaw), np.cos(yaw), 0.0])
            for e in range(len(st.exit_nodes)):
                route = offset_route(st, e, arc_scale, offset)
                plan = JE.route_plan(pose, route)
                fp = plan_poses(pose, plan, len(plan))
                pg, rg = side_gaps(gaps_fn, fp, car_half, near), side_gaps(gaps_fn, route_poses(route), car_half, near)
                rows.append({"town": town, "class": JE.exit_class(st, e),
                             "plan_gap": min(pg.values()), "route_gap": min(rg.values()),
                             **{f"{k}_gap_{side}": v[side] for k, v in (("plan", pg), ("route", rg))
                                for side in ("left", "right")}})
    return rows


def summary(rows, key):
    g = np.array([r[key] for r in rows])
    if not len(g):
        return "-"
    return f"{np.median(g):.2f} ({np.percentile(g, 10):.2f}, {(g < 0.5).mean():.2f})"


def side_cell(sc, k) -> str:
    """'inner / outer' median gaps of the routes sc (k: 'plan' or 'route')."""
    if not sc:
        return "-"
    sides = ("right", "left") if sc[0]["class"] == "right" else ("left", "right")
    return " / ".join(f"{np.median([r[f'{k}_gap_{side}'] for r in sc]):.2f}" for side in sides)


def class_table(rows, town_names, cell) -> list[str]:
    """A town x (exit class, plan/route) markdown table, `cell(routes, 'plan' | 'route')` each."""
    lines = ["| town | " + " | ".join(f"{c} plan | {c} route" for c in CLASSES) + " |",
             "|---|" + "---|" * (2 * len(CLASSES))]
    for town in town_names + ["pooled"]:
        sel = [r for r in rows if town == "pooled" or r["town"] == town]
        cells = [cell([r for r in sel if r["class"] == c], k) for c in CLASSES for k in ("plan", "route")]
        lines.append(f"| {town} | " + " | ".join(cells) + " |")
    return lines + [""]


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from collisions import box_gaps_fn

    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env

    scales = [float(s) for s in args.arc_scales.split(",") if s]
    offsets = [float(s) for s in args.lane_offsets.split(",") if s]
    if args.states_per_town < 1 or not scales or min(scales) <= 0:
        raise SystemExit("--states-per-town must be >= 1 and --arc-scales positive numbers")
    if not offsets or max(abs(o) for o in offsets) >= 1.0:
        raise SystemExit("--lane-offsets must be numbers in (-1, 1) m")
    t0 = time.time()
    town_names = [t for t in args.towns.split(",") if t]
    env = make_env(tuple(town_names), get_preset("cpu").env)
    states = {t: J.approach_states(t, args.states_per_town, args.seed) for t in town_names}
    gaps_fn = box_gaps_fn()
    out = {}
    lines = ["# Curb clearance of the expert's clean routes at junction approaches", "",
             f"{args.states_per_town} approach states per town (seed {args.seed}), every exit's clean route; "
             "car footprint 4.2 x 1.8 m against the curb boxes over the first 40 m. Each cell: median gap (m) "
             "(10th percentile, share of routes with a gap < 0.5 m). 'plan': the 8 waypoints 5 m apart joined "
             "by straight segments (how junction_exits.py scores a plan); 'route': the dense route.", ""]
    for scale, offset in [(s, o) for s in scales for o in offsets]:
        rows = measure(states, scale, gaps_fn, env._car_half, offset)
        out[str(scale) if offsets == [0.0] else f"{scale}_{offset}"] = rows
        lines += [f"Junction-arc tangent scale {scale:g}" + (" (the data's)" if scale == 0.9 else "")
                  + (f", the expert {offset:g} m left of the lane centre" if offset else "") + ":", ""]
        lines += class_table(rows, town_names, lambda sc, k: summary(sc, f"{k}_gap"))
        # which side the room is short on: in a left turn the inner side is the car's left (the
        # corner cut), the outer its right (the turn run wide); a right turn the other way round
        lines += ["Gap to the inner side / the outer side of the turn (median, m; straight: left / right):", ""]
        lines += class_table(rows, town_names, side_cell)
    lines.append(f"Wall time {time.time() - t0:.0f} s.")
    os.makedirs(os.path.dirname(args.out) or ".", exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump({"args": vars(args), "rows": out}, f)
    print("\n".join(lines))
    print("wrote", args.out)


if __name__ == "__main__":
    main()
