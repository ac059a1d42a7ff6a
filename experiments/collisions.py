"""What does the car hit? Every collision onset of the policy driving, classified.

Drives `--method` (default `random` = NoMaD*, the policy alone) from the same start poses and
keys as a sweep's seeds (`sweep.seed_keys`), `--calls` policy calls in every town, and keeps the
environment's own record of every simulation step: the exact pose and whether a collision began
there (`State.info["substep_pose"]`, `["substep_onset"]`; the env's latch, so a car grinding along
a curb is one onset) and whether it ended in collision (`["substep_contact"]`). Each onset is
classified by

- **what** was hit: the collision box nearest to overlapping the car's footprint at that pose
  (`env.env._rect_gaps`), by kind: a road-side curb, a junction corner curb (a curb piece within
  the junction's radius + 4 m of its node), a building, a tree trunk, a kiosk / statue / billboard;
- **where**: in a junction (the car within its radius + 6 m of a node) or on a road;
- **how the car was moving** over that call: a left or right turn (heading change > 20 degrees)
  or straight;
- **whose fault**: the plan's (the car's footprint placed along the executed part of the plan,
  every 0.5 m with the plan's heading, overlaps the box that was hit) or the tracking's (the plan
  is clear of it and the car is not: controller, dynamics, the corner cut between waypoints);
- **how long it lasted**: the simulation steps in collision from the onset to the next onset (or
  the run's end), in policy calls, and the car's slip over them (its body's yaw against the
  direction it moves: a car pressed into a curb that slides along it points into the curb).

PF counts each contact once, however long it lasts, so the report puts the contact share (the
share of all simulation steps that ended in collision, the env's `contact_percent`) beside it.

`--plan-shift M` (a probe, not a method): every plan the strategy hands the env is moved M metres
to the car's left first, what a policy that keeps M metres further left would plan (the car
settles M metres left of where the policy would drive it). The report and the plan-fault test
see the moved plans.

    python experiments/collisions.py --method random --seeds 0,1,2 --calls 300
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import Counter

import jax
import mujoco
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402
from _common import write_report  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
DURATION_BINS = ((0, 1, "< 1 call"), (1, 5, "1-5 calls"), (5, 20, "5-20 calls"), (20, math.inf, ">= 20 calls"))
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
    p.add_argument("--plan-shift", type=float, default=0.0, metavar="M",
                   help="probe: move every plan M metres to the car's left before the env tracks it")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(HERE, "results", "collisions"))
    args = p.parse_args(argv)
    if not abs(args.plan_shift) < 2.0:
        p.error("--plan-shift must be in (-2, 2) m")
    return args


def box_gaps_fn():
    import jax

    from vanderer_jax.env.env import _rect_gaps

    return jax.jit(jax.vmap(_rect_gaps, in_axes=(0, None, None)))


def plan_poses(start_pose, plan_robot, n_exec: int, env_cfg=None) -> np.ndarray:
    """Footprint poses along the executed part of the plan (from the car), every PLAN_STEP_M: the
    path the env's PID is told to follow (`EnvConfig.tracking`: straight between the waypoints, or
    the spline through them)."""
    from vanderer_jax.env.controller import tracked_targets

    plan = np.asarray(plan_robot, np.float64)
    local = plan[:n_exec] if env_cfg is None else np.asarray(
        tracked_targets(plan, n_exec, env_cfg.tracking, env_cfg.spline_points), np.float64)
    pts = np.concatenate([[start_pose[:2]], J.robot_to_world(start_pose, local)])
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
    """jit(vmap) over seeds of f(params, reset_keys, keys, plan_shift_m=0.0): per call the start
    pose and the executed plan, and per simulation step the pose, the collision onset flag and
    the in-collision flag. `plan_shift_m` (traced, one compile for any value): every plan moved
    that far to the car's left (robot frame +y) before the env tracks it."""
    import jax
    import jax.numpy as jnp

    from vanderer_jax import guidance

    def one(params, reset_key, key, plan_shift_m):
        state = env.reset(reset_key)
        memory = guidance.init_memory(params, cfg)

        def call(carry, k):
            state, memory = carry
            wp, memory, _ = guidance.guided_step(params, cfg, state.obs["rgb"], memory, k)
            wp = wp.at[..., 1].add(plan_shift_m)
            new = env.step(state, wp)
            return (new, memory), (state.info["pose"], wp, new.info["substep_pose"], new.info["substep_onset"],
                                   new.info["substep_contact"])

        (state, _), rec = jax.lax.scan(call, (state, memory), jax.random.split(key, num_calls))
        return state.metrics, rec

    run = jax.jit(jax.vmap(one, in_axes=(None, 0, 0, None)))
    return lambda params, reset_keys, keys, plan_shift_m=0.0: run(params, reset_keys, keys, jnp.float32(plan_shift_m))


def slip_deg(poses: np.ndarray) -> np.ndarray:
    """(n,) degrees between the body's yaw and the direction of motion into each pose (n, 3) from
    the one before (+ = the body points right of where it moves; 0 where it moves < 5 cm)."""
    p = np.asarray(poses, np.float64)
    v = np.diff(p[:, :2], axis=0, prepend=p[:1, :2])
    move = np.arctan2(v[:, 1], v[:, 0])
    a = (move - p[:, 2] + np.pi) % (2 * np.pi) - np.pi
    return np.degrees(np.where(np.hypot(v[:, 0], v[:, 1]) > 0.05, a, 0.0))


def contact_spans(sub_onsets: np.ndarray, sub_contact: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Per onset (in order), its flat step index and the flat indices of the steps in collision from
    it to the next onset or the run's end (the steps the env's latch holds that contact for)."""
    on = np.flatnonzero(np.asarray(sub_onsets).reshape(-1))
    hit = np.asarray(sub_contact).reshape(-1)
    ends = np.append(on[1:], hit.size)
    return [(int(a), a + np.flatnonzero(hit[a:b])) for a, b in zip(on, ends)]


def left_of(poses, boxes) -> np.ndarray:
    """(n, m) bool: whether box j lies left of pose i's heading, judged at the box's point nearest
    the pose's centre (poses (n, 3) [x, y, yaw]; boxes (m, 7): x, y, z, half x, half y, half z, yaw)."""
    poses, boxes = np.asarray(poses, np.float64), np.asarray(boxes, np.float64)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    d = poses[:, None, :2] - boxes[None, :, :2]  # (n, m, 2), in the world frame
    lx = np.clip(c * d[..., 0] + s * d[..., 1], -boxes[:, 3], boxes[:, 3])  # in the box frame, clipped
    ly = np.clip(-s * d[..., 0] + c * d[..., 1], -boxes[:, 4], boxes[:, 4])
    v = boxes[None, :, :2] + np.stack([c * lx - s * ly, s * lx + c * ly], -1) - poses[:, None, :2]
    return np.cos(poses[:, None, 2]) * v[..., 1] - np.sin(poses[:, None, 2]) * v[..., 0] > 0


def hit_side(pose, box) -> str:
    """Which side of the car the box is on: 'left' or 'right' of its heading (`left_of`)."""
    return "left" if left_of(np.asarray(pose)[None], np.asarray(box)[None])[0, 0] else "right"


def classify(town, start_poses, plans, sub_poses, sub_onsets, gaps_fn, car_half, n_exec, sub_contact=None,
             env_cfg=None):
    """One row per onset of one run: (calls, 3), (calls, H, 2), (calls, S, 3), (calls, S) in."""
    from vanderer_jax.env import towns as T

    boxes = np.asarray(town.collision_boxes, np.float32)
    kind = np.asarray(town.box_kind)[np.asarray(town.collision_source)]
    nodes = np.asarray(town.nodes, np.float64)
    radius = np.asarray(town.node_radius, np.float64)
    names = {T.KIND_BUILDING: "building", T.KIND_TRUNK: "tree trunk", T.KIND_KIOSK: "kiosk",
             T.KIND_STATUE: "statue", T.KIND_BILLBOARD: "billboard", T.KIND_TOWER: "tower"}
    rows = []
    n_sub = sub_onsets.shape[1]
    flat_poses = np.asarray(sub_poses, np.float64).reshape(-1, 3)
    slip = slip_deg(flat_poses)
    spans = contact_spans(sub_onsets, sub_contact if sub_contact is not None else sub_onsets)
    for (c, s), (_, held) in zip(zip(*np.nonzero(sub_onsets)), spans):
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
        side = hit_side(pose, boxes[b])
        pp = plan_poses(np.asarray(start_poses[c], np.float64), np.asarray(plans[c], np.float64), n_exec, env_cfg)
        g = np.asarray(gaps_fn(pp, car_half, boxes[b:b + 1]))[:, 0]
        rows.append({"call": int(c), "substep": int(s), "what": what, "where": where, "motion": motion,
                     "turn_deg": round(turn, 1), "fault": "plan" if (g < 0).any() else "tracking",
                     "side": side,
                     "contact_steps": int(len(held)), "contact_calls": round(len(held) / n_sub, 2),
                     "slip_deg_median": round(float(np.median(slip[held])), 1) if len(held) else 0.0,
                     "xy": np.round(pose[:2].astype(np.float64), 2).tolist()})
    return rows


def markdown(rows, per_run, args, info) -> str:
    calls = sum(r["calls"] for r in per_run)
    pf = np.mean([r["pf_percent"] for r in per_run]) if per_run else float("nan")
    lines = [f"# Collision onsets: `{args.method}`, {args.preset} preset{', ' + args.tag if args.tag else ''}", "",
             f"{len(per_run)} runs (towns {args.towns}; seeds {args.seeds}) x {args.calls} policy calls = {calls} "
             f"calls; {len(rows)} collision onsets; PF {pf:.2f} % (mean over runs). Overrides: "
             f"{', '.join(args.override) or 'none'}"
             + (f"; every plan moved {args.plan_shift:g} m to the car's left (`--plan-shift`)" if args.plan_shift else "")
             + f". Wall time {info['seconds']:.0f} s"
             + (f" (jax {info['jax']}, mujoco {info['mujoco']})." if "jax" in info else "."), ""]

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
    if rows and "side" in rows[0]:
        turns = [r for r in rows if r["motion"] != "straight"]
        # in a left turn the inner side is the left: a hit there cuts the corner, a hit on the
        # right runs wide
        lines.extend(["| the call's motion | box on the car's left | on its right |", "|---|---|---|"])
        for m in ("left turn", "straight", "right turn"):
            rs = [r for r in rows if r["motion"] == m]
            lines.append(f"| {m} | {sum(r['side'] == 'left' for r in rs)} | {sum(r['side'] == 'right' for r in rs)} |")
        inner = sum((r["side"] == "left") == (r["motion"] == "left turn") for r in turns)
        lines.extend(["", f"In turns, {inner} of {len(turns)} onsets hit the inner side (the corner cut), "
                      f"{len(turns) - inner} the outer (the turn run wide).", ""])
    contact = sum(r["contact_steps"] for r in per_run)
    steps = sum(r["sim_steps"] for r in per_run)
    n_sub = max(steps // max(calls, 1), 1)  # simulation steps per call
    lines.extend([f"**How long the contacts last.** {contact} of {steps} simulation steps ended in collision "
                  f"(contact share {100 * contact / max(steps, 1):.1f} %; PF counts each contact once). "
                  "Per onset, the steps in collision until the next onset, in policy calls; the slip is the "
                  "median angle between the body's yaw and its motion over them (+ = pointing right of it).", "",
                  "| contact length | onsets | share of all steps in collision | slip median (deg) |",
                  "|---|---|---|---|"])
    for lo, hi, name in DURATION_BINS:
        rs = [r for r in rows if lo <= r["contact_steps"] / n_sub < hi]
        held = sum(r["contact_steps"] for r in rs)
        slip = np.median([r["slip_deg_median"] for r in rs]) if rs else float("nan")
        lines.append(f"| {name} | {len(rs)} | {held / max(contact, 1):.2f} | {slip:+.1f} |")
    lines.append("")
    combo = Counter((r["what"], r["where"], r["motion"], r["fault"]) for r in rows)
    lines.extend(["| what | where | motion | fault | onsets |", "|---|---|---|---|---|"])
    for (w, wh, m, f), v in combo.most_common(12):
        lines.append(f"| {w} | {wh} | {m} | {f} | {v} |")
    lines.extend(["", "| town | runs | PF % per run | contact share % per run | onsets |", "|---|---|---|---|---|"])
    for t in sorted({r["town"] for r in per_run}):
        rs = [r for r in per_run if r["town"] == t]
        pfs = ", ".join(f"{r['pf_percent']:.2f}" for r in rs)
        cps = ", ".join(f"{r['contact_percent']:.1f}" for r in rs)
        lines.append(f"| {t} | {len(rs)} | {pfs} | {cps} | {sum(r['onsets'] for r in rs)} |")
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
        drive = drive_fn(cfg, env, args.calls)
        metrics, rec = jax.device_get(drive(params, jnp.stack(rk), jnp.stack(pk), args.plan_shift))
        town = towns.get_town(town_name)
        for i, seed in enumerate(seeds):
            r = classify(town, rec[0][i], rec[1][i], rec[2][i], rec[3][i], gaps_fn, env._car_half,
                         cfg.env.exec_waypoints, rec[4][i], cfg.env)
            for x in r:
                x.update(town=town_name, seed=seed)
            rows += r
            per_run.append({"town": town_name, "seed": seed, "calls": args.calls, "onsets": len(r),
                            "collisions": int(metrics["collisions"][i]), "pf_percent": float(metrics["pf_percent"][i]),
                            "contact_steps": int(np.sum(rec[4][i])), "sim_steps": int(np.size(rec[4][i])),
                            "contact_percent": float(metrics["contact_percent"][i])})
            # the env's contact share is the per-step flags' mean
            assert abs(100 * np.mean(rec[4][i]) - float(metrics["contact_percent"][i])) < 1e-3
            # the env's own count: every onset it recorded is classified here
            assert len(r) == int(metrics["collisions"][i]), (len(r), metrics["collisions"][i])
    # a run's trajectory depends on the libraries (and the batch) it ran with: record them
    info = {"seconds": time.time() - t0, "jax": jax.__version__, "mujoco": mujoco.__version__}
    write_report(f"{args.out}_{args.method}_{args.preset}" + (f"_{args.tag}" if args.tag else ""),
                 markdown(rows, per_run, args, info),
                 {"args": vars(args), "info": info, "runs": per_run, "onsets": rows})


if __name__ == "__main__":
    main()
