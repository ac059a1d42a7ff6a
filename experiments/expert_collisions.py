"""How often does the expert collide? The bound on what imitation can reach for PF.

The data collector's expert (`vanderer_jax.data.expert`: a lane-centre route, its next H
waypoints every 5 m handed to the same env, PID controller and collision test as the policy's)
drives from the same start poses as the policy's collision runs. Unlike in collection, a drive
goes on after a collision, so its PF is measured as the policy's is: 100 x calls with a collision
onset / calls. With `--lateral-noise` the route is shifted sideways as in the training data
(DART). No frame is rendered (the scan drops the camera, so XLA drops the renderer).

`--plan labels`: the car is handed, at every call, not the route's waypoints but what the policy
is trained to output there: the poses the expert itself reaches at its next H calls from the car's
state (a look-ahead copy of the env driven by the expert, the rollout discarded; in robot frame,
as `data.dataset` builds the labels). That is the plan of a perfect imitator of the data, tracked
by the same PID. If it collides where the route's waypoints do not, the labels themselves lead
into the curbs: the tracker cuts the corners of the route once while the expert drives (the
labels are that cut path) and again while it tracks a plan made of them.

    python experiments/expert_collisions.py --cars 16 --calls 300
    python experiments/expert_collisions.py --cars 16 --calls 300 --plan labels
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
HERE = os.path.dirname(os.path.abspath(__file__))


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--cars", type=int, default=16, help="start poses per town (the town's sampler, seed 0)")
    p.add_argument("--calls", type=int, default=300)
    p.add_argument("--lateral-noise", type=float, default=0.0, help="DART route noise std (m); 0 = lane centre")
    p.add_argument("--lane-offset", type=float, default=0.0, metavar="M",
                   help="the expert drives M metres left of the lane centre (ExpertConfig.lane_offset_m)")
    p.add_argument("--arc-tangent-scale", type=float, default=0.9, metavar="S",
                   help="the junction arcs' shape (ExpertConfig.arc_tangent_scale; the shipped data's: 1.5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--plan", default="route", choices=("route", "labels"),
                   help="route: the expert's waypoints; labels: its own next H call poses (the training labels)")
    p.add_argument("--override", action="append", default=[], metavar="env.FIELD=VALUE",
                   help="env config override, e.g. env.exec_waypoints=3 (repeatable)")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(HERE, "results", "expert_collisions"))
    args = p.parse_args(argv)
    if args.cars < 1 or args.calls < 1:
        raise SystemExit("--cars and --calls must be >= 1")
    if args.lateral_noise < 0:
        raise SystemExit("--lateral-noise must be >= 0")
    if not abs(args.lane_offset) < 1.0 or not args.arc_tangent_scale > 0:
        raise SystemExit("--lane-offset must be in (-1, 1) m and --arc-tangent-scale > 0")
    return args


def drive_fn(env, cfg, num_calls, plan: str = "route"):
    """jit: every car follows its route for `num_calls` calls; per call (route valid, collision
    onsets, steps in contact). Collisions do not end a drive. `plan="labels"`: the waypoints
    handed to the env are the car's own poses after each of the next H expert calls from its
    state (module docstring)."""
    import jax
    import jax.numpy as jnp

    from vanderer_jax.data import expert

    step = jax.vmap(env.step)
    need = cfg.index_step * cfg.horizon

    def run(routes, st):
        rgb0 = st.obs["rgb"]

        def expert_call(s, prog, wp=None):
            """One expert call from env state `s`: the route's next waypoints (or `wp`, robot
            frame) stepped; returns (state, progress, deviation, route left)."""
            prog, w, dev, left = jax.vmap(expert.route_waypoints, (0, 0, 0, 0, None))(
                routes.points, routes.length, prog, s.info["pose"], cfg)
            s2 = step(s, w if wp is None else wp(s, prog))
            return s2.replace(obs={"rgb": rgb0}), prog, dev, left  # the frame is never used: no render

        def label_plan(s, prog):
            """(B, H, 2) robot frame: where the expert's next H calls from `s` take the car."""
            def ahead(carry, _):
                s2, pr, _, _ = expert_call(*carry)
                return (s2, pr), s2.info["pose"][:, :2]

            _, xy = jax.lax.scan(ahead, (s, prog), None, length=cfg.horizon)
            return jax.vmap(expert._world_to_robot)(s.info["pose"], jnp.swapaxes(xy, 0, 1))

        def one(carry, _):
            st2, prog, dev, left = expert_call(*carry, wp=label_plan if plan == "labels" else None)
            ok = (left >= need) & (dev <= cfg.max_deviation)
            return (st2, prog), (ok, st2.info["collision_onsets"], jnp.sum(st2.info["substep_contact"], -1))

        prog0 = jnp.zeros(st.info["pose"].shape[:1], jnp.int32)
        _, rec = jax.lax.scan(one, (st, prog0), None, length=num_calls)
        return rec

    return jax.jit(run)


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax.numpy as jnp
    from tqdm import tqdm

    from vanderer_jax.config import get_preset
    from vanderer_jax.data import expert, planner
    from vanderer_jax.env import make_env, towns

    sys.path.insert(0, HERE)
    from _common import write_report
    from collisions import parse_override

    cfg = get_preset(args.preset)
    for o in args.override:
        cfg = parse_override(cfg, o)
    ecfg = expert.ExpertConfig(lateral_noise_m=args.lateral_noise, lane_offset_m=args.lane_offset,
                               arc_tangent_scale=args.arc_tangent_scale)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    rows = []
    for town_name in tqdm([t for t in args.towns.split(",") if t], desc="expert", unit="town"):
        env = make_env(town_name, cfg.env)
        town = towns.get_town(town_name)
        poses0 = expert.start_poses(town, args.seed, args.cars)
        routes = expert.plan_routes([town], [planner.RoadGraph.from_town(town)], np.zeros(args.cars, np.int32),
                                    poses0, expert.route_length_needed(args.calls, cfg.env, ecfg), rng, ecfg)
        st = expert.reset_at_batch(env, jnp.asarray(poses0), jnp.zeros(args.cars, jnp.int32))
        ok, onsets, contact = (np.asarray(x) for x in drive_fn(env, ecfg, args.calls, args.plan)(routes, st))
        calls = int(ok.sum())
        hit_calls = int(((onsets > 0) & ok).sum())
        rows.append({"town": town_name, "cars": args.cars, "valid_calls": calls, "onset_calls": hit_calls,
                     "pf_percent": 100.0 * hit_calls / max(calls, 1),
                     "contact_percent": 100.0 * float((contact * ok).sum()) / max(calls * cfg.env.substeps, 1),
                     "cars_with_an_onset": int(((onsets > 0) & ok).any(0).sum())})
    info = {"seconds": time.time() - t0}
    total = sum(r["valid_calls"] for r in rows)
    hits = sum(r["onset_calls"] for r in rows)
    lines = [f"# How often the expert collides ({args.preset} preset{', ' + args.tag if args.tag else ''})", "",
             f"`python experiments/expert_collisions.py --cars {args.cars} --calls {args.calls} --lateral-noise "
             f"{args.lateral_noise} --lane-offset {args.lane_offset:g} --arc-tangent-scale {args.arc_tangent_scale:g} "
             f"--plan {args.plan}" + "".join(f" --override {o}" for o in args.override)
             + "`: the data collector's expert (its route "
             + (f"{args.lane_offset:g} m left of the lane centre" if args.lane_offset else "on the lane centre")
             + ", next 8 waypoints every 5 m, the same env and PID)"
             + ("; the plan handed to the env at every call is the expert's own next 8 call poses from the car's "
                "state (the training labels: a perfect imitator's plan)" if args.plan == "labels" else "")
             + f" from {args.cars} start poses per town; a drive goes on after a collision. PF = 100 x calls with a "
             f"collision onset / calls on a valid route. Wall time {info['seconds']:.0f} s.", "",
             "| town | cars | calls | PF (%) | contact share (%) | cars with an onset |", "|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['town']} | {r['cars']} | {r['valid_calls']} | {r['pf_percent']:.2f} | "
                     f"{r['contact_percent']:.2f} | {r['cars_with_an_onset']} |")
    lines.append(f"| all | {sum(r['cars'] for r in rows)} | {total} | {100.0 * hits / max(total, 1):.2f} | "
                 f"{np.mean([r['contact_percent'] for r in rows]):.2f} | {sum(r['cars_with_an_onset'] for r in rows)} |")
    text = "\n".join(lines) + "\n"
    write_report(f"{args.out}_{args.preset}" + (f"_{args.tag}" if args.tag else ""), text,
                 {"args": vars(args), "info": info, "towns": rows})


if __name__ == "__main__":
    main()
