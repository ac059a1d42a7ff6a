"""Town03's node-0 funnel: where a car that misses the hairpin ends up, and who gets there.

Node 0 of town03 joins two roads at 40 degrees (the north road and the diagonal) and nothing
else: a car arriving on one must turn 140 degrees onto the other. Past the node the two roads'
outer curbs run on and meet 16 m south of it, so the junction is a funnel that narrows to a
point. The car's controller only drives forward, so a car that drives into it cannot turn round.

Two measurements:

1. `--runs DIR[,DIR...]` (stored runs: folders or .txz archives of `table1.py --runs`): every
   town03 run whose car enters the funnel (`in_funnel`), the call it entered, how long it stayed
   and whether it was still there at the end (a stall).
2. `--weights NAME=DIR[,...]` (policies; `shipped` = the shipped weights): the share of the
   policy's plans (DDIM, `--samples` prior draws per state) with a waypoint in the funnel, at
   states on the expert's hairpin route and at states driven straight on past the approach
   lane's end (the car that missed the turn), both approaches, context poses on the same line.

    python experiments/hairpin_funnel.py --runs experiments/results/runs_cpu_full_v9 \
        --weights shipped,ft7=build/ship_w
"""

from __future__ import annotations

import argparse
import glob
import io
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TOWN = "town03"
NODE = 0
FUNNEL_Y_MAX = 37.0  # m: 3 m past node 0 (y = 40) towards the funnel's tip (y ~ 24)
FUNNEL_RADIUS = 20.0  # m from node 0
ROUTE_OFFSETS_M = (-12, -8, -4, 0, 3, 6)  # along the hairpin route, from the approach lane's end
STRAIGHT_OFFSETS_M = (0, 3, 6, 9, 12, 15)  # straight on past the approach lane's end


def in_funnel(xy) -> np.ndarray:
    """(..., >= 2) world points -> (...,) bool: inside town03's node-0 funnel."""
    p = np.asarray(xy, np.float64)
    return (p[..., 1] < FUNNEL_Y_MAX) & (np.hypot(p[..., 0] - 40.0, p[..., 1] - 40.0) < FUNNEL_RADIUS)


def check_geometry() -> None:
    """The constants describe town03 as built: node 0 at (40, 40) with exactly two roads."""
    from vanderer_jax.env import towns

    town = towns.get_town(TOWN)
    if not np.allclose(town.nodes[NODE], (40.0, 40.0)) or len(town.successors(NODE)) != 2:
        raise SystemExit(f"{TOWN}'s node {NODE} is not the two-road corner at (40, 40) this script "
                         f"describes: {town.nodes[NODE]}, successors {town.successors(NODE)}")


def _run_files(path: str) -> dict[str, bytes]:
    """{basename: bytes} of the town03 `.decisions.npz` files of a runs folder or of its archive
    (`X.txz` is folder `X`); the archive's runs that the folder lacks are unpacked first, as the
    other scripts do (`_common.unpack_runs`)."""
    from _common import unpack_runs

    folder = path[: -len(".txz")] if path.endswith(".txz") else path
    if not (os.path.isdir(folder) or os.path.exists(folder + ".txz")):
        raise SystemExit(f"--runs: {path!r} is neither a runs folder nor a .txz archive")
    unpack_runs(folder)
    out = {}
    for f in sorted(glob.glob(os.path.join(folder, f"*_{TOWN}_s*.decisions.npz"))):
        with open(f, "rb") as fh:
            out[os.path.basename(f)] = fh.read()
    return out


def scan_runs(path: str, stall_window: int = 50) -> list[dict]:
    rows = []
    for name, blob in _run_files(path).items():
        poses = np.load(io.BytesIO(blob))["poses"]  # (calls, 3), padded with the last pose
        f = in_funnel(poses[:, :2])
        method, _, seed = name[: -len(".decisions.npz")].rpartition(f"_{TOWN}_s")
        moved_end = float(np.linalg.norm(poses[-1, :2] - poses[-1 - stall_window, :2]))
        first = int(np.argmax(f)) if f.any() else -1
        rows.append({"runs": os.path.basename(path.rstrip("/")), "method": method, "seed": int(seed),
                     "calls": int(len(poses)), "entered": bool(f.any()), "first_call": first,
                     "calls_in_funnel": int(f.sum()),
                     # a stall: in the funnel at the end and not moving (a run that reached its
                     # distance is padded with its last pose, so check where that pose is)
                     "stalled": bool(f[-1] and moved_end < 3.0),
                     "end_pose": [round(float(v), 2) for v in poses[-1]]})
    return rows


def plot(runs_rows, path: str) -> None:
    """The corner: collidable boxes, lanes, the hairpin routes, the funnel and the stalled ends."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from vanderer_jax.env import towns

    town = towns.get_town(TOWN)
    c = np.asarray(town.nodes[NODE], np.float64)
    fig, ax = plt.subplots(figsize=(6, 6))
    for q in towns.box_corners_2d(town.collision_boxes):
        if np.linalg.norm(q.mean(0) - c) < 60:
            ax.fill(q[:, 0], q[:, 1], color="0.6")
    for pl in town.lane_polylines:
        pl = np.asarray(pl)
        if np.min(np.linalg.norm(pl[:, :2] - c, axis=1)) < 60:
            ax.plot(pl[:, 0], pl[:, 1], color="0.3", lw=0.6, ls="--")
    for frm, to in ((6, 5), (5, 6)):
        r = towns.route_polyline(town, [frm, NODE, to], arc_tangent_scale=1.5)
        ax.plot(r[:, 0], r[:, 1], color="tab:green", lw=1.2)
    a = np.linspace(0, 2 * np.pi, 200)
    ring = c + FUNNEL_RADIUS * np.c_[np.cos(a), np.sin(a)]
    ring = ring[ring[:, 1] < FUNNEL_Y_MAX]
    ring = ring[np.argsort(np.arctan2(ring[:, 1] - c[1], ring[:, 0] - c[0]))]  # one arc, west to east
    ax.fill(ring[:, 0], ring[:, 1], fill=False, edgecolor="tab:red", lw=0.8, ls=":")  # arc + chord
    stalled = [r for r in runs_rows if r["stalled"]]
    for r in stalled:
        x, y, yaw = r["end_pose"]
        ax.plot(x, y, "o", color="tab:red", ms=4)
        ax.arrow(x, y, 2.5 * np.cos(yaw), 2.5 * np.sin(yaw), color="tab:red", head_width=0.8, lw=0.6)
    ax.plot(*c, "k+", ms=10)
    ax.set_xlim(c[0] - 30, c[0] + 35)
    ax.set_ylim(c[1] - 25, c[1] + 40)
    ax.set_aspect("equal")
    ax.set_title(f"{TOWN} node {NODE}: curbs (grey), hairpin routes (green),\n"
                 f"the funnel (red dotted) and the {len(stalled)} stalled runs' end poses (red)", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plan_states():
    """(label, approach-from node, offset m, (4, 3) poses oldest first) on the hairpin route and
    straight on past the lane's end, for both approaches to node 0."""
    from vanderer_jax.env import towns

    town = towns.get_town(TOWN)
    out = []
    for frm, to in ((6, 5), (5, 6)):
        lane = town.lane_polylines[town.lanes_between(frm, NODE)[-1]]
        a_len = towns._polyline_length(lane)
        route = towns.route_polyline(town, [frm, NODE, to], arc_tangent_scale=1.5)
        for ds in ROUTE_OFFSETS_M:
            out.append(("route", frm, ds, np.stack([J._pose_at(route, a_len + ds - k * J.CALL_SPACING_M)
                                                    for k in (3, 2, 1, 0)])))
        end = np.asarray(lane[-1], np.float64)
        t = np.asarray(lane[-1] - lane[-2], np.float64)
        t /= np.linalg.norm(t)
        yaw = float(np.arctan2(t[1], t[0]))
        for ds in STRAIGHT_OFFSETS_M:
            out.append(("straight", frm, ds, np.stack([np.r_[end + (ds - k * J.CALL_SPACING_M) * t, yaw]
                                                       for k in (3, 2, 1, 0)]).astype(np.float32)))
    return out


def plan_shares(weights: list[tuple[str, str | None]], samples: int, seed: int, preset: str):
    import jax
    import jax.numpy as jnp

    from vanderer_jax import guidance, policy, pretrained
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env

    base = get_preset(preset)
    env = make_env((TOWN,), base.env)
    states = plan_states()
    H = base.policy.horizon
    out = {}
    plans = None
    for name, wdir in weights:
        params, cfg, _ = pretrained.load_params(base, "random", town=TOWN, weights_dir=wdir)
        if plans is None:
            def _plans(params, poses, key):
                frames = jax.vmap(lambda p: env.render_pose(0, p))(poses)
                c_t = policy.encode_context(params.policy, cfg.policy, guidance.encode_frames(params, cfg, frames))
                x_T = jax.random.normal(key, (samples, H, 2))
                return policy.actions_to_waypoints(
                    policy.denoise_actions(params.policy, cfg.policy, c_t, x_T, None), cfg.policy)
            plans = jax.jit(_plans)
        shares = []
        for i, (_, _, _, poses) in enumerate(states):
            wp = np.asarray(plans(params, jnp.asarray(poses), jax.random.fold_in(jax.random.key(seed), i)))
            shares.append(float(in_funnel(J.robot_to_world(poses[-1], wp)).any(-1).mean()))
        out[name] = shares
    return [(kind, frm, ds) for kind, frm, ds, _ in states], out


def markdown(runs_rows, plan_rows, args, info) -> str:
    lines = [f"# Town03's node-0 funnel ({args.preset} preset)", "",
             f"The funnel: y < {FUNNEL_Y_MAX} m and within {FUNNEL_RADIUS} m of node 0 (40, 40), past the "
             "node where the two roads' outer curbs close to a point 16 m south of it.", ""]
    if runs_rows:
        lines += ["## Stored runs", "",
                  "| runs | method | town03 runs | entered the funnel | stalled in it | entries (seed: first call, calls inside) |",
                  "|---|---|---|---|---|---|"]
        keys = sorted({(r["runs"], r["method"]) for r in runs_rows})
        for rk, m in keys:
            rs = [r for r in runs_rows if (r["runs"], r["method"]) == (rk, m)]
            ent = [r for r in rs if r["entered"]]
            det = ", ".join(f"s{r['seed']}: {r['first_call']}, {r['calls_in_funnel']}" for r in ent) or "-"
            lines.append(f"| {rk} | {m} | {len(rs)} | {len(ent)} | {sum(r['stalled'] for r in rs)} | {det} |")
        lines.append("")
    if plan_rows:
        states, shares = plan_rows
        lines += ["## Plans into the funnel", "",
                  f"Share of {args.samples} DDIM plans from the prior (one state each) with a waypoint in the "
                  "funnel. `route`: on the expert's hairpin route, metres from the approach lane's end "
                  "(negative: before it); `straight`: driven straight on past the lane's end. Approach from "
                  "node 6 = down the diagonal, node 5 = down the north road.", "",
                  "| state | " + " | ".join(shares) + " |", "|---|" + "---|" * len(shares)]
        for j, (kind, frm, ds) in enumerate(states):
            lines.append(f"| {kind}, from node {frm}, {ds:+d} m | "
                         + " | ".join(f"{shares[n][j]:.3f}" for n in shares) + " |")
        lines.append("")
    lines.append(f"Wall time {info['seconds']:.0f} s, the 2-core CPU.")
    return "\n".join(lines) + "\n"


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--runs", default="", help="comma-separated runs folders or .txz archives")
    p.add_argument("--weights", default="",
                   help="comma-separated NAME=DIR (or `shipped`) policies whose plans are sampled")
    p.add_argument("--samples", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(HERE, "results", "hairpin_funnel"))
    return p.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    if not args.runs and not args.weights:
        raise SystemExit("give --runs, --weights or both")
    if args.samples < 1:
        raise SystemExit("--samples must be >= 1")
    check_geometry()
    t0 = time.time()
    runs_rows = [r for path in args.runs.split(",") if path for r in scan_runs(path)]
    weights = []
    for item in (w for w in args.weights.split(",") if w):
        name, _, wdir = item.partition("=")
        weights.append((name, wdir or None))
    plan_rows = plan_shares(weights, args.samples, args.seed, args.preset) if weights else None
    info = {"seconds": time.time() - t0}
    J.write_results(f"{args.out}_{args.preset}",
                    {"args": vars(args), "info": info, "runs": runs_rows,
                     "plans": None if plan_rows is None else {"states": plan_rows[0], "shares": plan_rows[1]}},
                    markdown(runs_rows, plan_rows, args, info))
    if runs_rows:
        plot(runs_rows, f"{args.out}_{args.preset}.png")
        print(f"wrote {args.out}_{args.preset}.png")


if __name__ == "__main__":
    main()
