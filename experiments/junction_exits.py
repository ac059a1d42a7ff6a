"""Which way do the policies turn at junctions, and is the bias in the net or in the sampling?

At junction-approach states (experiments/_junctions.py: the car on a lane's centre 15-30 m before
a junction with >= 2 exits besides the U-turn; its 4 context views rendered at the true poses
behind it), N plans are sampled from

- our diffusion policy (the town's shipped fine-tune) with DDIM (the default sampler) and with
  the literal DDPM chain, and
- the NoMaD baseline (its own DDPM sampler, raw frames),

and each plan's final waypoint is classified by the exit it ends in (`_junctions.classify_exit`),
each exit as left / straight / right by the signed angle between the approach heading and the
exit's direction (|angle| < 35 degrees: straight). The expert's choice at the same state is the
share of exits taken by the data collector's own route rule (`data.planner.random_route` from the
approach lane: a shortest route to a random goal 60-300 m away), over 400 routes.

Per town and pooled: the share of plans that end in a left / straight / right exit (unclassified
plans, still in the junction or back the way they came, counted apart), normalised by what each
state offers (share of left exits among the exits present, etc.), and the same for the expert.
A second table names the plans that end still inside the junction disc (mid-turn, as the expert's
own 8-waypoint plans often do in big junctions) by the exit route they lie nearest to
(`route_exits`).

If both samplers over the same net are biased alike, the bias is in the net (training, context or
data), not in the sampling.

**Curb clips**: the share of plans whose car footprint, placed every 0.5 m along the whole plan
from the car with the segment's heading (collisions.plan_poses), overlaps a curb (sidewalk box):
the plans that would drive into a curb if the car tracked them exactly. The expert's reference is
the same test on its clean lane-centre route through each exit (8 waypoints 5 m apart from the
car's projection, weighted by the route rule's exit shares): what the labels would be without
route noise. With `--route-noise` (default 0.3 m, the shipped policy's data) the same for the
data collector's noisy routes (8 draws per exit), and for them faded to the lane centre at the
nodes (`ExpertConfig.lateral_noise_fade_m` = 10 m).

`--closed-loop CALLS`: instead of one-shot samples, the car is placed at the oldest context pose
(3 calls, ~13.5 m, behind the approach state) and the policy drives it for CALLS calls, replanning
every call as in a run (NoMaD*: our DP with DDIM, one sample per call; NoMaD: its own sampler,
first of `nomad_samples`); the exit is the one the car's final position lies in. Where the
one-shot shares are balanced and the closed-loop ones are not, the bias comes from replanning
through the junction, not from the net's distribution at the approach.

    python experiments/junction_exits.py --states-per-town 50 --samples 32
    python experiments/junction_exits.py --states-per-town 50 --closed-loop 10
"""

from __future__ import annotations

import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
CLASSES = ("left", "straight", "right")
STRAIGHT_DEG = 35.0
SAMPLERS = ("dp_ddim", "dp_ddpm", "nomad")
LABEL = {"dp_ddim": "our DP, DDIM (default)", "dp_ddpm": "our DP, literal DDPM", "nomad": "NoMaD (DDPM)",
         "expert": "expert route rule"}
LABEL.update({k + "_route": v + ", by route" for k, v in list(LABEL.items()) if k != "expert"})


def parse_args(argv=None):
    p = J.study_parser(__doc__.split("\n")[0], states_per_town=50)
    p.add_argument("--samples", type=int, default=32, help="plans per state and sampler")
    p.add_argument("--routes", type=int, default=400, help="expert routes per state")
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--tag", default="", help="suffix of the output files (e.g. the weights' name)")
    p.add_argument("--closed-loop", type=int, default=0, metavar="CALLS",
                   help="drive CALLS policy calls from 3 calls before each state instead of sampling once")
    p.add_argument("--route-noise", type=float, default=0.3, metavar="M",
                   help="curb clips of the expert's routes with the data's lateral noise too (std M; 0: not)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "junction_exits"))
    return p.parse_args(argv)


def exit_class(state: J.ApproachState, e: int) -> str:
    """left / straight / right of exit `e`, from the approach heading."""
    h = np.array([math.cos(float(state.pose[2])), math.sin(float(state.pose[2]))])
    d = state.exit_dirs[e]
    ang = math.degrees(math.atan2(h[0] * d[1] - h[1] * d[0], h @ d))
    return "straight" if abs(ang) < STRAIGHT_DEG else ("left" if ang > 0 else "right")


def expert_exits(state: J.ApproachState, n: int, seed: int) -> np.ndarray:
    """(E,) share of `n` expert routes from the approach lane that leave by each exit."""
    from vanderer_jax.data import planner
    from vanderer_jax.data.expert import ExpertConfig
    from vanderer_jax.env import towns

    graph = planner.RoadGraph.from_town(towns.get_town(state.town))
    ec = ExpertConfig()
    rng = np.random.default_rng([seed, state.lane, 77])
    counts = np.zeros(len(state.exit_nodes))
    for _ in range(n):
        path, _ = planner.random_route(graph, rng, (state.from_node, state.node), ec.min_route, ec.max_route)
        if len(path) > 2 and path[2] in state.exit_nodes:
            counts[state.exit_nodes.index(path[2])] += 1
    return counts / max(counts.sum(), 1.0)


def curb_boxes(town_name: str) -> np.ndarray:
    """(B, 7) float32: the town's curb (sidewalk) collision boxes."""
    from vanderer_jax.env import towns

    town = towns.get_town(town_name)
    boxes = np.asarray(town.collision_boxes, np.float32)
    kind = np.asarray(town.box_kind)[np.asarray(town.collision_source)]
    return boxes[kind == towns.KIND_SIDEWALK]


def plan_clips(pose, plans, boxes, gaps_fn, car_half, n_exec: int | None = None) -> np.ndarray:
    """(n,) bool: plan k's footprint (robot-frame waypoints (n, H, 2) from `pose`; its first
    `n_exec` waypoints, default all) overlaps a box."""
    from collisions import plan_poses

    near = boxes[np.hypot(*(boxes[:, :2] - np.asarray(pose[:2])).T) < 60.0]
    if not len(near):
        return np.zeros(len(plans), bool)
    fps = [plan_poses(np.asarray(pose, np.float64), np.asarray(p, np.float64), n_exec or len(p)) for p in plans]
    fp = np.concatenate(fps)
    n = len(fp)  # padded to a multiple of 512 poses (and boxes to 64), so gaps_fn compiles a few shapes
    fp = np.concatenate([fp, np.repeat(fp[:1], -n % 512, axis=0)])
    near = np.concatenate([near, np.repeat(near[:1], -len(near) % 64, axis=0)])
    gaps = np.asarray(gaps_fn(fp, car_half, near)).min(axis=1)[:n]
    ends = np.cumsum([len(f) for f in fps])
    return np.array([(g < 0).any() for g in np.split(gaps, ends[:-1])])


def exit_route(state: J.ApproachState, e: int, arc_tangent_scale: float = 0.9) -> np.ndarray:
    """(n, 2) float64: the lane-centre route from the approach lane through the junction into
    exit `e` (one node on), every 0.5 m from the car's projection on it."""
    from vanderer_jax.data import planner
    from vanderer_jax.env import towns

    town = towns.get_town(state.town)
    lane = int(town.lane_index[state.lane])
    node = state.exit_nodes[e]
    pl = planner.resample_polyline(np.asarray(towns.route_polyline(
        town, [state.from_node, state.node, node, *_onward(town, state.node, node)], lane=lane, step=0.5,
        arc_tangent_scale=arc_tangent_scale), np.float64), 0.5)
    return pl[int(np.argmin(np.linalg.norm(pl - state.pose[:2], axis=1))):]


def expert_route_plans(state: J.ApproachState, n_wp: int = 8, spacing: float = 5.0, ecfg=None, rng=None,
                       draws: int = 1, arc_tangent_scale: float = 0.9) -> np.ndarray:
    """(E * draws, n_wp, 2) robot-frame waypoints of the expert route through each exit: the
    lane-centre polyline from the approach lane through the junction into the exit, from the
    car's projection on it, every `spacing` m; with `ecfg` (an ExpertConfig with lateral noise)
    shifted sideways as the data collector's noisy routes are (`draws` per exit, the process
    started from its stationary spread, faded at the nodes if `ecfg` says so). `arc_tangent_scale`:
    `towns.route_polyline`'s junction-arc shape."""
    from vanderer_jax.data import expert
    from vanderer_jax.data import planner
    from vanderer_jax.env import towns

    town = towns.get_town(state.town)
    out = []
    for e in range(len(state.exit_nodes)):
        pl = exit_route(state, e, arc_tangent_scale)
        for _ in range(draws if ecfg is not None else 1):
            q = pl
            if ecfg is not None:
                burn = int(4 * ecfg.lateral_noise_length_m / ecfg.resolution)  # forget the 0 start
                off = expert.lateral_noise(len(pl) + burn, ecfg, rng)[burn:]
                if ecfg.lateral_noise_fade_m > 0:
                    off = off * expert.node_fade(pl, town.nodes, town.node_radius, ecfg.lateral_noise_fade_m)
                q = planner.resample_polyline(expert.shift_sideways(pl, off), 0.5)
            out.append(route_plan(np.asarray(state.pose, np.float64), q, n_wp, spacing))
    return np.asarray(out)


def route_plan(pose: np.ndarray, route: np.ndarray, n_wp: int = 8, spacing: float = 5.0) -> np.ndarray:
    """(n_wp, 2) robot-frame waypoints every `spacing` m along `route` (points 0.5 m apart) from
    the car at `pose` (3,): the plan a route makes, clamped at the route's end."""
    idx = np.minimum(np.arange(1, n_wp + 1) * int(round(spacing / 0.5)), len(route) - 1)
    d = route[idx] - pose[:2]
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)


ROUTE_TOL_M = 3.5  # a plan end farther than this from every exit's route follows none of them
ROUTE_MARGIN_M = 0.5  # nearer than this to a second route too: still where the routes share a lane


def route_exits(state: J.ApproachState, world_xy, routes=None) -> np.ndarray:
    """(N,) the exit whose lane-centre route (`exit_route`) each world point (N, 2) lies nearest
    to, or -1: farther than ROUTE_TOL_M from every route, or within ROUTE_MARGIN_M of the nearest
    two (the approach they share). Unlike `J.classify_exit`, this names the exit of a plan that
    ends mid-turn inside the junction disc: in big junctions (town05) a plan of 8 call poses, like
    its labels, often does not leave the disc in a turn."""
    if routes is None:
        routes = [exit_route(state, e) for e in range(len(state.exit_nodes))]
    pts = np.asarray(world_xy, np.float64).reshape(-1, 2)
    d = np.stack([np.linalg.norm(pts[:, None] - r[None], axis=-1).min(1) for r in routes], 1)  # (N, E)
    order = np.sort(d, axis=1)
    best = np.argmin(d, axis=1)
    ok = order[:, 0] <= ROUTE_TOL_M
    if d.shape[1] > 1:
        ok &= order[:, 1] - order[:, 0] >= ROUTE_MARGIN_M
    return np.where(ok, best, -1).astype(np.int64)


def _onward(town, a: int, b: int) -> list[int]:
    """One more node past b (away from a), so that the route runs on into the exit road."""
    from vanderer_jax.data import planner

    g = planner.RoadGraph.from_town(town)
    nxt = [int(v) for u, v in np.asarray(g.arcs) if int(u) == b and int(v) != a]
    return nxt[:1]


def expert_shares(ex: np.ndarray, cls: list[str]) -> dict:
    """The expert's left / straight / right shares from its per-exit shares `ex` (E,)."""
    out = {c: float(sum(ex[e] for e in range(len(cls)) if cls[e] == c)) for c in CLASSES}
    return {**out, "unclassified": 0.0}


def expert_clip(state, ex, boxes, gaps_fn, car_half, ecfg=None, rng=None, draws: int = 8) -> float:
    """Share of the expert's routes through the exits (`expert_route_plans`; with `ecfg`'s noise,
    `draws` per exit) that clip a curb, weighted by its exit shares `ex` (E,)."""
    plans = expert_route_plans(state, ecfg=ecfg, rng=rng, draws=draws)
    clip = plan_clips(state.pose, plans, boxes, gaps_fn, car_half).reshape(len(ex), -1).mean(1)
    return float(np.dot(ex, clip)) if ex.sum() > 0 else float(clip.mean())


def build(cfg, env):
    """One jitted function: N plans (robot-frame waypoints) of each sampler at one state."""
    import dataclasses

    import jax

    from vanderer_jax import guidance, policy

    pc = {"dp_ddim": dataclasses.replace(cfg.policy, sampler="ddim"),
          "dp_ddpm": dataclasses.replace(cfg.policy, sampler="ddpm")}
    K, H = cfg.policy.num_diffusion_steps, cfg.policy.horizon
    nc = cfg.nomad

    def sample(params, town_index, poses, key, n):
        frames = jax.vmap(lambda p: env.render_pose(town_index, p))(poses)  # (4, S, S, 3)
        latents = guidance.encode_frames(params, cfg, frames)
        c_t = policy.encode_context(params.policy, cfg.policy, latents)
        k = jax.random.split(key, 4)
        x_T = jax.random.normal(k[0], (n, H, 2))
        chain = jax.random.normal(k[1], (K, n, H, 2))
        out = {}
        for name, p in pc.items():
            acts = policy.denoise_actions(params.policy, p, c_t, x_T, chain if p.sampler == "ddpm" else None)
            out[name] = policy.actions_to_waypoints(acts, p)  # (n, H, 2)
        c_n = policy.encode_context_nomad(params.nomad, nc, frames[-nc.context_frames:])
        xn = jax.random.normal(k[2], (n, nc.horizon, 2))
        cn = jax.random.normal(k[3], (nc.num_diffusion_steps, n, nc.horizon, 2))
        out["nomad"] = guidance.nomad_noise_to_waypoints(params, cfg, c_n, xn.reshape(n, -1), cn)
        return out

    return jax.jit(sample, static_argnums=(4,))


DRIVERS = ("random", "nomad")
LABEL.update({"random": "NoMaD* closed loop (our DP, DDIM)", "nomad_cl": "NoMaD closed loop"})


def build_drive(cfg_by, env, calls: int):
    """{strategy: jit(vmap over states)(params, town_index, start poses (B, 3), keys (B,)) -> the
    car's final (B, 2) position and (B, calls, 3) poses} for NoMaD* and NoMaD."""
    import jax

    from vanderer_jax import guidance

    fns = {}
    for strategy, cfg in cfg_by.items():
        def one(params, town_index, pose, key, cfg=cfg):
            state = env.reset_at(pose, town_index)
            memory = guidance.init_memory(params, cfg)

            def call(carry, k):
                state, memory = carry
                wp, memory, _ = guidance.guided_step(params, cfg, state.obs["rgb"], memory, k)
                state = env.step(state, wp)
                return (state, memory), state.info["pose"]

            _, poses = jax.lax.scan(call, (state, memory), jax.random.split(key, calls))
            return poses

        fns[strategy] = jax.jit(jax.vmap(one, in_axes=(None, None, 0, 0)))
    return fns


def closed_loop(args, town_names, states, base):
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from vanderer_jax import pretrained
    from vanderer_jax.env import make_env

    env = make_env(tuple(town_names), base.env)
    cfg_by, fns, rows = {}, None, []
    for ti, town in enumerate(tqdm(town_names, desc="closed loop", unit="town")):
        params = {}
        for strategy in DRIVERS:
            params[strategy], cfg_by[strategy], _ = pretrained.load_params(
                base.replace(guidance={"strategy": strategy}), strategy, town=town, weights_dir=args.weights)
        if fns is None:
            fns = build_drive(cfg_by, env, args.closed_loop)
        sts = states[town]
        starts = jnp.asarray(np.stack([st.context[0] for st in sts]))
        keys = jax.random.split(jax.random.fold_in(jax.random.key(args.seed), ti), len(sts))
        out = {s: np.asarray(fns[s](params[s], ti, starts, keys)) for s in DRIVERS}
        for si, st in enumerate(sts):
            cls = [exit_class(st, e) for e in range(len(st.exit_nodes))]
            row = {"town": town, "lane": st.lane, "node": st.node, "exit_classes": cls,
                   "offered": {c: cls.count(c) / len(cls) for c in CLASSES}}
            for s in DRIVERS:
                lab = J.classify_exit(st, out[s][si, -1, :2])
                key = "random" if s == "random" else "nomad_cl"
                row[key] = {c: float(lab >= 0 and cls[lab] == c) for c in CLASSES}
                row[key]["unclassified"] = float(lab < 0)
                row[key + "_final_pose"] = out[s][si, -1].round(2).tolist()
            ex = expert_exits(st, args.routes, args.seed)
            row["expert"] = expert_shares(ex, cls)
            rows.append(row)
    return rows


def shares(rows, key):
    """Pooled shares of plans per class (over classified plans) and of unclassified plans, and the
    share each class has among the exits the states offer (the uniform-choice reference)."""
    tot = {c: 0.0 for c in CLASSES}
    offered = {c: 0.0 for c in CLASSES}
    unclassified = []
    for r in rows:
        for c in CLASSES:
            tot[c] += r[key][c]
            offered[c] += r["offered"][c]
        unclassified.append(r[key].get("unclassified", 0.0))
    s = sum(tot.values())
    o = sum(offered.values())
    return ({c: tot[c] / s if s else float("nan") for c in CLASSES}, float(np.mean(unclassified)),
            {c: offered[c] / o for c in CLASSES})


def share_table(rows, towns, keys) -> list[str]:
    """Markdown rows: per town and pooled, each key's exit shares and the exits offered."""
    lines = ["| town | who | left | straight | right | unclassified |", "|---|---|---|---|---|---|"]
    for t in list(towns) + ["pooled"]:
        rs = rows if t == "pooled" else [r for r in rows if r["town"] == t]
        if not rs:
            continue
        for key in keys:
            sh, un, off = shares(rs, key)
            lines.append(f"| {t} | {LABEL[key]} | {sh['left']:.2f} | {sh['straight']:.2f} | {sh['right']:.2f} "
                         f"| {un:.2f} |")
        lines.append(f"| {t} | offered | {off['left']:.2f} | {off['straight']:.2f} | {off['right']:.2f} | |")
    return lines


def clip_table(rows, towns) -> list[str]:
    keys = (*SAMPLERS, "expert", *(k for k in ("expert_noisy", "expert_faded") if rows and k + "_clip" in rows[0]))
    lines = ["| town | " + " | ".join(LABEL[k] for k in keys) + " |", "|---|" + "---|" * len(keys)]
    for t in list(towns) + ["pooled"]:
        rs = rows if t == "pooled" else [r for r in rows if r["town"] == t]
        if rs and all(k + "_clip" in r for r in rs for k in keys):
            lines.append(f"| {t} | " + " | ".join(f"{np.mean([r[k + '_clip'] for r in rs]):.3f}" for k in keys) + " |")
    return lines


def markdown(rows, towns, args, info) -> str:
    if args.closed_loop:
        return markdown_closed_loop(rows, towns, args, info)
    lines = [f"# Junction exits of the policies ({args.preset} preset{', ' + args.tag if args.tag else ''})", "",
             f"{info['states']} junction approaches ({args.states_per_town} per town, 15-30 m before the junction, "
             f"seed {args.seed}), {args.samples} plans per state and sampler; a plan's exit is the one its final "
             f"waypoint lies in; left / straight / right by the angle to the approach heading "
             f"(straight: |angle| < {STRAIGHT_DEG:.0f} deg). Shares are over classified plans; 'unclassified' "
             f"= plans ending in the junction disc or back the way they came. Expert: the data collector's route "
             f"rule from the same lane ({args.routes} routes per state). 'offered': each class's share of the exits "
             f"the states have (a uniform choice).", "",
             *share_table(rows, towns, (*SAMPLERS, "expert")),
             "", f"The same plans, those that the rule above leaves unclassified named by the exit route their final "
             f"waypoint lies nearest to (`route_exits`: within {ROUTE_TOL_M:g} m of it and {ROUTE_MARGIN_M:g} m nearer "
             f"than to any other; 'unclassified': near none, or still on the approach the routes share). This names "
             f"the exit of a plan that ends mid-turn in the junction disc, as the expert's own 8-waypoint plans often "
             f"do in town05's big junctions.", "",
             *share_table(rows, towns, tuple(k for k in (*(n + "_route" for n in SAMPLERS), "expert")
                                             if rows and k in rows[0])),
             "", "Curb clips: share of plans whose footprint along the whole plan overlaps a curb (module "
             "docstring); the expert's is its clean route through each exit, weighted by its exit shares.", "",
             *clip_table(rows, towns),
             "", f"Wall time {info['seconds']:.0f} s (compile {info['compile_seconds']:.0f} s).", ""]
    return "\n".join(lines)


def markdown_closed_loop(rows, towns, args, info) -> str:
    lines = [f"# Junction exits taken in closed loop ({args.preset} preset{', ' + args.tag if args.tag else ''})", "",
             f"{info['states']} junction approaches ({args.states_per_town} per town, seed {args.seed}); the car starts "
             f"3 calls before each and its policy drives {args.closed_loop} calls, replanning every call; the exit is "
             f"the one its final position lies in (shares over the runs that left the junction; 'unclassified': "
             f"still in it, or back the way it came). Expert: the data collector's route rule ({args.routes} "
             f"routes per state).", "",
             *share_table(rows, towns, ("random", "nomad_cl", "expert")),
             "", f"Wall time {info['seconds']:.0f} s.", ""]
    return "\n".join(lines)


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from tqdm import tqdm

    from vanderer_jax import pretrained
    from vanderer_jax.cli import enable_compilation_cache

    if args.states_per_town < 1 or args.samples < 1 or args.routes < 1 or args.closed_loop < 0 or args.route_noise < 0:
        raise SystemExit("--states-per-town, --samples and --routes must be >= 1, --closed-loop and --route-noise >= 0")
    enable_compilation_cache()
    t0 = time.time()
    town_names, base, env, states = J.approach_study(args.towns, args.preset, args.states_per_town, args.seed)
    if args.closed_loop:
        rows = closed_loop(args, town_names, states, base)
        info = {"states": len(rows), "seconds": time.time() - t0}
        return write(args, rows, town_names, info, "_closed_loop")
    fn, rows, compile_s = None, [], 0.0
    from vanderer_jax.data.expert import ExpertConfig

    noisy = {}
    if args.route_noise > 0:  # the data collector's noisy routes, and the same faded at the nodes
        noisy = {"expert_noisy": ExpertConfig(lateral_noise_m=args.route_noise),
                 "expert_faded": ExpertConfig(lateral_noise_m=args.route_noise, lateral_noise_fade_m=10.0)}
        LABEL.update({"expert_noisy": f"expert route + noise {args.route_noise:g} m",
                      "expert_faded": f"expert route + noise {args.route_noise:g} m faded at nodes (10 m)"})
    nrng = np.random.default_rng([args.seed, 991])
    bar = tqdm(total=sum(len(v) for v in states.values()), desc="junction exits", unit="state")
    for ti, town in enumerate(town_names):
        params, cfg, _ = pretrained.load_params(base, "random", town=town, weights_dir=args.weights)
        nparams, _, _ = pretrained.load_params(base, "nomad", town=town, weights_dir=args.weights)
        params = params._replace(nomad=nparams.nomad)
        if fn is None:
            fn = build(cfg, env)
            from collisions import box_gaps_fn

            gaps_fn = box_gaps_fn()
        boxes = curb_boxes(town)
        for si, st in enumerate(states[town]):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), ti), si)
            t1 = time.time()
            out = jax.device_get(fn(params, ti, st.poses, key, args.samples))
            if not rows:
                compile_s = time.time() - t1
            cls = [exit_class(st, e) for e in range(len(st.exit_nodes))]
            row = {"town": town, "lane": st.lane, "node": st.node, "dist": st.dist, "exit_classes": cls,
                   "offered": {c: cls.count(c) / len(cls) for c in CLASSES}}
            routes = [exit_route(st, e) for e in range(len(st.exit_nodes))]
            for name in SAMPLERS:
                ends = J.robot_to_world(st.pose, np.asarray(out[name])[:, -1])
                lab = J.classify_exits(st, ends)
                by_route = np.where(lab >= 0, lab, route_exits(st, ends, routes))  # still in the junction: its route
                row[name + "_route"] = {c: float(sum(cls[e] == c for e in by_route if e >= 0)) / args.samples
                                        for c in CLASSES}
                row[name + "_route"]["unclassified"] = float(np.mean(by_route < 0))
                row[name + "_route_labels"] = by_route.tolist()
                row[name + "_clip"] = float(plan_clips(st.pose, out[name], boxes, gaps_fn, env._car_half).mean())
                row[name] = {c: float(sum(cls[e] == c for e in lab if e >= 0)) / args.samples for c in CLASSES}
                row[name]["unclassified"] = float(np.mean(lab < 0))
                row[name + "_labels"] = lab.tolist()
            ex = expert_exits(st, args.routes, args.seed)
            row["expert"] = expert_shares(ex, cls)
            row["expert_clip"] = expert_clip(st, ex, boxes, gaps_fn, env._car_half)
            for key, ecfg in noisy.items():
                row[key + "_clip"] = expert_clip(st, ex, boxes, gaps_fn, env._car_half, ecfg, nrng)
            rows.append(row)
            bar.update(1)
    bar.close()
    info = {"states": len(rows), "seconds": time.time() - t0, "compile_seconds": compile_s}
    return write(args, rows, town_names, info, "")


def write(args, rows, town_names, info, suffix):
    J.write_results(f"{args.out}{suffix}_{args.preset}" + (f"_{args.tag}" if args.tag else ""),
                    {"args": vars(args), "info": info, "states": rows}, markdown(rows, town_names, args, info))


if __name__ == "__main__":
    main()
