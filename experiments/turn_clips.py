"""How often does a policy call's executed plan run into a curb on the way through a junction?

PF counts collision onsets per policy call, and 85-95 % of the policy's onsets are in junctions
with the executed plan itself overlapping the curb (`collisions.py`, 'plan' fault). A 30-run
PF check holds ~70 onsets (+-12 by Poisson noise alone), so it cannot tell two policies apart
that differ by less than a fifth. This asks the same question one call at a time, on many
states:

- States on the expert's own way through a junction: for junction-approach lanes
  (`_junctions.approach_states`) and one of the junction's exits each (drawn in turn), the car on
  the lane-centre route through that exit (`junction_exits.exit_route`, the towns' default arcs
  unless `--arc-tangent-scale`), from `--before` m before the node to `--after` m past it, with
  its heading along the route and its 3 context views rendered at the route poses 4.5 m apart
  behind it (the call spacing of the data).
- At each state N plans of each sampler (`junction_exits.build`: our DP with DDIM, the default,
  and with the literal DDPM chain; NoMaD) and the expert's label there (the route's next 8
  points 5 m apart).
- **Executed clip**: the plan's first `env.exec_waypoints` waypoints (what the controller
  tracks before it replans), joined from the car by straight segments, with the car's footprint
  placed every 0.5 m along them (`collisions.plan_poses`, the test behind the 'plan' fault),
  overlap a curb. **Whole-plan clip**: the same over all 8 waypoints (as `junction_exits.py`).
- **How far the plans turn**: the signed distance of the plan's 2nd waypoint beside the route
  (`route_offset`; + towards the inside of the turn), in left and right turns with the car in the
  junction disc. Measured against the route, not the label: in turns the car's call step (4.5-4.8
  m) is shorter than the labels' 5 m spacing, so a label-based offset mixes spacing into it.

The expert's route is clear by construction of the towns (every way through every junction is,
`tests/test_towns.py`); its 8-point label joined by straight chords clips in a handful of states
(a tight town03 left turn), so nearly every clip is the net's. Per town, per turn class of the
exit (left / straight / right by the approach heading) and per where the car is (before the
junction disc, in it, past it), the share of plans that clip.

    python experiments/turn_clips.py --approaches-per-town 40 --samples 32
    python experiments/turn_clips.py --weights DIR --arc-tangent-scale 1.5 --tag NAME

**Off the route** (`--perturb-yaw-deg Y --perturb-offset-m D`, the mechanism test of the junction
perturbations a policy may train on, `data/recovery.junction_perturbed_windows`): each state's
car and its context poses are turned by psi ~ U(-Y, Y) and shifted by d ~ U(-D, D) along the
route's right normal (redrawn, up to 8 times, while the car's footprint would overlap a box;
the state is dropped after that), and the table "Way back to the route" gives, per sampler, the
mean of the car's distance from the nearest of the junction's exit routes less its 2nd
waypoint's (the plans may take another exit than the drawn one): positive when the plans head
back onto an expert path, zero when they keep the car's offset, negative when they leave it
further. Run it unperturbed too: there the car is on a route and the value is minus the plans'
own spread beside the routes.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
SAMPLERS = ("dp_ddim", "dp_ddpm", "nomad")
WHO = (*SAMPLERS, "expert")
LABEL = {"dp_ddim": "our DP, DDIM (default)", "dp_ddpm": "our DP, literal DDPM", "nomad": "NoMaD (DDPM)",
         "expert": "expert label"}
WHERE = ("before", "in", "past")
CLASSES = ("left", "straight", "right")
ROUTE_STEP_M = 0.5


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--approaches-per-town", type=int, default=40, help="states per town (one exit each)")
    p.add_argument("--samples", type=int, default=32, help="plans per state and sampler")
    p.add_argument("--before", type=float, default=15.0, help="first car position, metres before the node")
    p.add_argument("--after", type=float, default=10.0, help="last car position, metres past the node")
    p.add_argument("--arc-tangent-scale", type=float, default=None,
                   help="the route's junction-arc shape (default: the towns' own, towns.ARC_TANGENT_SCALE)")
    p.add_argument("--perturb-yaw-deg", type=float, default=0.0, help="turn each car by up to this (see above)")
    p.add_argument("--perturb-offset-m", type=float, default=0.0, help="shift each car by up to this off the route")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--tag", default="", help="suffix of the output files (e.g. the weights' name)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "turn_clips"))
    args = p.parse_args(argv)
    if args.approaches_per_town < 1 or args.samples < 1:
        p.error("--approaches-per-town and --samples must be >= 1")
    if args.before < 0 or args.after < 0 or args.before + args.after <= 0:
        p.error("--before and --after must be >= 0 and span some road")
    if args.arc_tangent_scale is not None and args.arc_tangent_scale <= 0:
        p.error("--arc-tangent-scale must be > 0")
    if not 0 <= args.perturb_yaw_deg < 90 or args.perturb_offset_m < 0:
        p.error("--perturb-yaw-deg must be in [0, 90) and --perturb-offset-m >= 0")
    return args


def perturb(town, poses: np.ndarray, rng, yaw_deg: float, offset_m: float, tries: int = 8):
    """`poses` (C, 3) turned by psi ~ U(-yaw_deg, yaw_deg) and shifted by d ~ U(-offset_m,
    offset_m) along each pose's right normal, clear of every box
    (`recovery.draw_clear_perturbation`): (poses, psi in degrees, d), or None after `tries` draws."""
    from vanderer_jax.data.recovery import draw_clear_perturbation

    got = draw_clear_perturbation(town, poses, rng, yaw_deg, offset_m, tries)
    if got is None:
        return None
    q, psi, d = got
    return q.astype(np.float32), math.degrees(psi), float(d)


def turn_states(town_name: str, n: int, seed: int, before: float, after: float,
                arc_tangent_scale: float | None = None, perturb_yaw_deg: float = 0.0,
                perturb_offset_m: float = 0.0) -> list[dict]:
    """`n` deterministic states on the expert's way through the junctions of `town_name`: the
    approach lanes in turn (`_junctions.approach_states` order), the exits of each drawn in turn,
    the car's distance to the node uniform in [-before, after] along the route. Each is a dict:
    town, lane, node, exit, turn (its class), where (before / in / past the junction disc),
    to_node_m, `poses` (4, 3) world [x, y, yaw] oldest first, `label` (8, 2) the expert's
    waypoints in the car's frame, `route` (n, 2) the world route from 5 m behind the car on."""
    from junction_exits import exit_class, exit_route
    from vanderer_jax.env import towns

    town = towns.get_town(town_name)
    scale = towns.ARC_TANGENT_SCALE if arc_tangent_scale is None else float(arc_tangent_scale)
    approaches = J.approach_states(town_name, n, seed)
    rng = np.random.default_rng([int(seed), towns.TOWN_NAMES.index(town_name), 5151])
    back = J.CONTEXT_POSES * J.CALL_SPACING_M
    out = []
    for k, st0 in enumerate(approaches):
        # the route from as far back on the lane as the state allows, so the context fits behind
        st = J.make_state(town, st0.lane, dist=1e6)
        e = int(rng.permutation(len(st.exit_nodes))[0]) if len(st.exit_nodes) > 1 else 0
        route = exit_route(st, e, scale)
        s_node = ROUTE_STEP_M * int(np.argmin(np.linalg.norm(route - st.node_xy, axis=1)))
        total = ROUTE_STEP_M * (len(route) - 1)
        s_car = float(np.clip(s_node + rng.uniform(-before, after), back, total - 1.0))
        pts = [towns._point_at(route, s_car - j * J.CALL_SPACING_M) for j in range(J.CONTEXT_POSES, -1, -1)]
        poses = np.array([[p[0], p[1], math.atan2(t[1], t[0])] for p, t in pts], np.float32)
        psi = d_off = 0.0
        if perturb_yaw_deg > 0 or perturb_offset_m > 0:
            got = perturb(town, poses, rng, perturb_yaw_deg, perturb_offset_m)
            if got is None:
                continue
            poses, psi, d_off = got
        pose = poses[-1].astype(np.float64)
        i0 = int(round(s_car / ROUTE_STEP_M))
        idx = np.minimum(i0 + np.arange(1, 9) * int(round(5.0 / ROUTE_STEP_M)), len(route) - 1)
        d = route[idx] - pose[:2]
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        label = np.stack([c * d[:, 0] + s_ * d[:, 1], -s_ * d[:, 0] + c * d[:, 1]], 1)
        dist_node = float(np.linalg.norm(pose[:2] - st.node_xy))
        where = "in" if dist_node <= st.node_radius else ("before" if s_car < s_node else "past")
        ahead = route[max(i0 - 10, 0): i0 + int(60 / ROUTE_STEP_M)]  # the route from 5 m behind to 60 m ahead
        # every exit's route near the car (the plans may take another exit than the drawn one)
        routes = []
        for e2 in range(len(st.exit_nodes)):
            r2 = route if e2 == e else exit_route(st, e2, scale)
            j2 = int(np.argmin(np.linalg.norm(r2 - pose[:2], axis=1)))
            routes.append(r2[max(j2 - 10, 0): j2 + int(60 / ROUTE_STEP_M)])
        out.append(dict(town=town_name, lane=st.lane, node=st.node, exit=e, turn=exit_class(st, e),
                        where=where, to_node_m=float(s_car - s_node), poses=poses, label=label, route=ahead,
                        routes=routes, index=k, psi_deg=psi, shift_m=d_off))
    return out


def route_offset(route, xy) -> np.ndarray:
    """(n,) signed distance (m, + = left) of world points (n, 2) from the polyline `route` (m, 2),
    against its nearest segment: how far a plan's waypoint lies beside the expert's path,
    whatever the spacing of the plan's waypoints along it."""
    a, b = route[:-1], route[1:]
    ab = b - a
    t = np.clip(np.einsum("nmk,mk->nm", xy[:, None] - a[None], ab) / np.maximum((ab * ab).sum(1), 1e-12), 0, 1)
    foot = a[None] + t[..., None] * ab[None]
    d = np.linalg.norm(xy[:, None] - foot, axis=-1)
    j = np.argmin(d, axis=1)
    r = xy - foot[np.arange(len(xy)), j]
    side = np.sign(ab[j, 0] * r[:, 1] - ab[j, 1] * r[:, 0])
    return side * d[np.arange(len(xy)), j]


def nearest_route_m(routes, xy) -> np.ndarray:
    """(n,) distance (m) of world points (n, 2) from the nearest of the exit `routes`."""
    return np.min([np.abs(route_offset(r, xy)) for r in routes], axis=0)


def shares(rows, key, pred=lambda r: True):
    rs = [r for r in rows if pred(r)]
    return (float(np.mean([r[key] for r in rs])), len(rs)) if rs else (float("nan"), 0)


def grouped_table(rows, towns, who, key_suffix, group, values, fmt, only=lambda r: True) -> list[str]:
    """Markdown rows: per town (and pooled) x value of `group`, the mean of each of `who`'s
    `<who><key_suffix>` over the states that `only` keeps."""
    lines = [f"| town | {'car' if group == 'where' else 'turn'} | states | " + " | ".join(LABEL[w] for w in who) + " |",
             "|" + "---|" * (3 + len(who))]
    for t in (*towns, "pooled"):
        for v in values:
            def pred(r, t=t, v=v):
                return (t == "pooled" or r["town"] == t) and (v == "all" or r[group] == v) and only(r)
            n = shares(rows, who[0] + key_suffix, pred)[1]
            if n:
                lines.append(f"| {t} | {v} | {n} | "
                             + " | ".join(format(shares(rows, w + key_suffix, pred)[0], fmt) for w in who) + " |")
    return lines


def table(rows, towns, key_suffix, group) -> list[str]:
    """The share of each sampler's plans (and the expert's label) that clip, by turn or by where."""
    vals = {"turn": CLASSES, "where": WHERE}[group]
    return grouped_table(rows, towns, WHO, key_suffix, group, (*vals, "all"), ".3f")


def inside_table(rows, towns) -> list[str]:
    """How far each sampler's 2nd waypoint lies inside the turn, left and right turns, car in the disc."""
    return grouped_table(rows, towns, SAMPLERS, "_inside_m", "turn", ("left", "right"), "+.2f",
                         only=lambda r: r["where"] == "in")


def back_table(rows, towns) -> list[str]:
    """How far each sampler's 2nd waypoint comes back towards the route, by where the car is."""
    return grouped_table(rows, towns, SAMPLERS, "_back_m", "where", (*WHERE, "all"), "+.2f")


def markdown(rows, towns, args, info) -> str:
    n_exec = info["exec_waypoints"]
    perturbed = args.perturb_yaw_deg > 0 or args.perturb_offset_m > 0
    off = [
        "## Way back to the route", "",
        "The cars on a route (unperturbed): the mean of minus the 2nd waypoint's distance from the nearest exit "
        "route (m), the plans' own spread beside the expert's paths.", "",
        *back_table(rows, towns), ""] if not perturbed else [
        "## Way back to the route", "",
        f"Every car turned by psi ~ U(+-{args.perturb_yaw_deg:g}) degrees and shifted by d ~ "
        f"U(+-{args.perturb_offset_m:g}) m off the route (mean |psi| "
        f"{np.mean([abs(r['psi_deg']) for r in rows]):.1f} degrees, mean |d| "
        f"{np.mean([abs(r['shift_m']) for r in rows]):.2f} m). Mean of the car's distance from the nearest exit "
        "route less its 2nd waypoint's (m): + = the plans head back onto an expert path.", "",
        *back_table(rows, towns), ""]
    return "\n".join([
        f"# Plans that clip a curb on the way through a junction ({args.preset} preset"
        f"{', ' + args.tag if args.tag else ''})", "",
        f"{len(rows)} states ({args.approaches_per_town} per town, seed {args.seed}) on the expert's lane-centre "
        f"route through one exit of a junction (arcs {info['arc_tangent_scale']:g}), the car {args.before:g} m before "
        f"to {args.after:g} m past the node, heading along the route, its context views at the route poses 4.5 m "
        f"apart behind it; {args.samples} plans per state and sampler. Share of plans whose footprint (every 0.5 m "
        f"from the car) along the first {n_exec} waypoints (**executed**: what the controller tracks before it "
        f"replans) overlaps a curb; the expert's is its 8-waypoint label there. Weights: {info['weights']}.", "",
        "## Executed part, by the exit's turn", "", *table(rows, towns, "_exec", "turn"), "",
        "## Executed part, by where the car is (before the junction disc, in it, past it)", "",
        *table(rows, towns, "_exec", "where"), "",
        "## Whole plan (8 waypoints), by the exit's turn", "", *table(rows, towns, "_whole", "turn"), "",
        "## How far the plans turn: the 2nd waypoint's mean distance beside the expert's route (m)", "",
        "Towards the inside of the turn (+: the plan turns more than the route, -: less, wider); left and "
        "right turns, the car in the junction disc.", "",
        *inside_table(rows, towns), "", *off,
        f"Wall time {info['seconds']:.0f} s (compile {info['compile_seconds']:.0f} s).", ""])


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from tqdm import tqdm

    from collisions import box_gaps_fn
    from curiosity_cost_study import parse_towns
    from junction_exits import build, curb_boxes, plan_clips
    from vanderer_jax import pretrained
    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env, towns as towns_mod

    enable_compilation_cache()
    t0 = time.time()
    try:
        town_names = parse_towns(args.towns)
    except ValueError as e:
        raise SystemExit(str(e)) from None
    base = get_preset(args.preset)
    env = make_env(tuple(town_names), base.env)
    n_exec = int(base.env.exec_waypoints)
    states = {t: turn_states(t, args.approaches_per_town, args.seed, args.before, args.after,
                             args.arc_tangent_scale, args.perturb_yaw_deg, args.perturb_offset_m)
              for t in town_names}
    fn, gaps_fn, rows, compile_s, shas = None, box_gaps_fn(), [], 0.0, {}
    bar = tqdm(total=sum(len(v) for v in states.values()), desc="turn clips", unit="state")
    for ti, town in enumerate(town_names):
        params, cfg, man = pretrained.load_params(base, "random", town=town, weights_dir=args.weights)
        nparams, _, _ = pretrained.load_params(base, "nomad", town=town, weights_dir=args.weights)
        params = params._replace(nomad=nparams.nomad)
        shas[town] = str((man.get("policy") or {}).get("sha256", ""))[:8]
        if fn is None:
            fn = build(cfg, env)
        boxes = curb_boxes(town)
        for si, st in enumerate(states[town]):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), ti), si)
            t1 = time.time()
            out = jax.device_get(fn(params, ti, st["poses"], key, args.samples))
            if not rows:
                compile_s = time.time() - t1
            pose = st["poses"][-1]
            row = {k: v for k, v in st.items() if k not in ("poses", "label", "route", "routes")}
            row["pose"] = pose.tolist()
            plans = {**{w: np.asarray(out[w]) for w in SAMPLERS}, "expert": st["label"][None]}
            inside = {"left": 1.0, "right": -1.0}.get(st["turn"], 0.0)
            for w, p in plans.items():
                row[w + "_exec"] = float(plan_clips(pose, p, boxes, gaps_fn, env._car_half, n_exec).mean())
                row[w + "_whole"] = float(plan_clips(pose, p, boxes, gaps_fn, env._car_half).mean())
                # + : the plan's 2nd waypoint lies inside the route's turn (turns more), - : wider
                row[w + "_inside_m"] = float(np.mean(route_offset(st["route"], J.robot_to_world(pose, p[:, 1]))) * inside)
                # distance to the nearest exit route, the car's less the 2nd waypoint's: + = back onto one
                row[w + "_back_m"] = float(nearest_route_m(st["routes"], pose[None, :2].astype(np.float64))[0]
                                           - np.mean(nearest_route_m(st["routes"], J.robot_to_world(pose, p[:, 1]))))
            rows.append(row)
            bar.update(1)
    bar.close()
    info = {"states": len(rows), "seconds": time.time() - t0, "compile_seconds": compile_s,
            "exec_waypoints": n_exec, "weights": args.weights or "shipped",
            "arc_tangent_scale": towns_mod.ARC_TANGENT_SCALE if args.arc_tangent_scale is None
            else args.arc_tangent_scale, "policy_sha": shas}
    J.write_results(f"{args.out}_{args.preset}" + (f"_{args.tag}" if args.tag else ""),
                    {"args": vars(args), "info": info, "states": rows}, markdown(rows, town_names, args, info))
    return rows


if __name__ == "__main__":
    main()
