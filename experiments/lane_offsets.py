"""Does the car drive off the lane centre in finished runs? (numpy over stored trajectories)

For every run JSON of a sweep folder (`<method>_townXX_sN.json`, the car's position at every
simulation step), every position on the open road (farther than node_radius + 2 m from every
node) gets a heading from the positions either side (steps moving < 0.05 m are skipped), the
nearest point of a lane centre line whose direction is within 45 degrees of that heading (the
lanes resampled at 0.5 m), the signed lateral offset from it (+ = right of the lane centre, in
the driving direction; right-hand traffic, so + is towards the right curb or the next lane) and
the heading error against the lane tangent (+ = turned right). Offset statistics use the samples
with such a lane within 3 m; the rest (wrong side of the road, off the lanes) are counted apart.

'approach': the samples in the last 30 m of road before the car enters a junction disc it passes
through (junction_passes.passes: nodes with >= 3 roads), also split by the exit the car then took.

Curb margin: the right curb (sidewalk slab) stands lane_width / 2 = 1.75 m right of every
rightmost lane's centre; the car collides as a 4.2 m stadium of radius 0.9 m (mjcf.py), so it
keeps 1.75 - 0.9 - offset - 1.2 |sin(heading error)| metres to the curb: 0.85 m at offset 0,
0.10 m at +0.75 m; 'gap<0.25' is the share of rightmost-lane samples closer than 0.25 m.

    python experiments/lane_offsets.py --runs experiments/results/runs_cpu_300_ddim --methods random,vanderer

`--expert` adds the expert's own drives (data/expert.py, the driver that collected the training
data) as the row 'expert': from the start pose of every run of the first method, as many policy
calls as that run, its simulation-step positions read from the env after every call. If the
expert sits on the lane centre and the policy does not, the policy learned the offset itself.
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
os.environ.setdefault("JAX_PLATFORMS", "cpu")  # _common imports jax; only --expert runs it

import jax  # noqa: E402
from tqdm.auto import tqdm  # noqa: E402

from _junctions import write_results  # noqa: E402
from junction_passes import CLASSES, DISC_MARGIN_M, arclength, passes  # noqa: E402
from vanderer_jax.data.recovery import LANE_STEP_M, MATCH_DEG, MATCH_M, lane_points, match  # noqa: E402
from vanderer_jax.env import towns  # noqa: E402

MIN_STEP_M = 0.05
HEAD_STEPS = 4  # heading from positions this many steps either side
APPROACH_M = 30.0
CAPSULE_R, CAPSULE_HALF = towns.CAR_WIDTH / 2, towns.CAR_LENGTH / 2 - towns.CAR_WIDTH / 2


def run_samples(xy, town, lanes):
    """Per-sample arrays of one trajectory (S, 2): open-road samples, their match, and for the
    approach samples the exit class taken (else '')."""
    pts, tan, right = lanes
    nodes = np.asarray(town.nodes, np.float64)
    radius = np.asarray(town.node_radius, np.float64)
    d_node = np.linalg.norm(xy[:, None] - nodes[None], axis=-1)
    open_road = np.all(d_node > radius + DISC_MARGIN_M, axis=1)
    k = HEAD_STEPS
    head = np.zeros_like(xy)
    head[k:-k] = xy[2 * k:] - xy[:-2 * k]
    step = np.zeros(len(xy))
    step[1:] = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    keep = open_road & (step >= MIN_STEP_M) & (np.linalg.norm(head, axis=1) > 1e-6)
    head = head / np.maximum(np.linalg.norm(head, axis=1), 1e-9)[:, None]
    s = arclength(xy)
    exit_class = np.full(len(xy), "", dtype=object)
    for ps in passes(xy, town):
        a = ps["substep"]
        exit_class[(s > s[a] - APPROACH_M) & (np.arange(len(xy)) < a)] = ps["class"]
    sel = np.flatnonzero(keep)
    idx, dist, offset, err = match(xy[sel], head[sel], pts, tan)
    gap = (town.lane_width / 2 - CAPSULE_R - offset - CAPSULE_HALF * np.abs(np.sin(np.radians(err))))
    gap = np.where((idx >= 0) & right[np.maximum(idx, 0)], gap, np.nan)
    return {"dist": dist, "offset": offset, "err": err, "gap": gap, "exit": exit_class[sel]}


def stats(r: dict) -> dict:
    on = r["dist"] <= MATCH_M
    off, err, gap = r["offset"][on], r["err"][on], r["gap"][on]
    gap = gap[np.isfinite(gap)]
    out = {"samples": int(len(on)), "matched": int(on.sum()), "no_lane_3m": float(np.mean(~on)) if len(on) else math.nan}
    if not on.any():
        return out
    pct = np.percentile(off, [10, 25, 50, 75, 90])
    out.update(median=float(pct[2]), mean=float(off.mean()), p10=float(pct[0]), p25=float(pct[1]),
               p75=float(pct[3]), p90=float(pct[4]), abs_gt_1=float(np.mean(np.abs(off) > 1.0)),
               right_gt_075=float(np.mean(off > 0.75)), left_lt_m075=float(np.mean(off < -0.75)),
               err_median_deg=float(np.median(err)), abs_err_gt_10deg=float(np.mean(np.abs(err) > 10)),
               curb_gap_median=float(np.median(gap)) if len(gap) else math.nan,
               curb_gap_lt_025=float(np.mean(gap < 0.25)) if len(gap) else math.nan)
    return out


def concat(rs):
    return {k: np.concatenate([r[k] for r in rs]) for k in rs[0]}


def subset(r, mask):
    return {k: v[mask] for k, v in r.items()}


HEADER = ("| method | town | samples | median | mean | p10 | p25 | p75 | p90 | abs>1.0 | >+0.75 | <-0.75 "
          "| no lane <=3 m | head. err median (deg) | abs err>10 deg | curb gap median | gap<0.25 |")


def row(method, town, st):
    if "median" not in st:
        return f"| {method} | {town} | {st['samples']} |" + " - |" * 15
    f = lambda v, d=2: "-" if v != v else f"{v:+.{d}f}"  # noqa: E731
    return (f"| {method} | {town} | {st['samples']} | {f(st['median'])} | {f(st['mean'])} | {f(st['p10'])} "
            f"| {f(st['p25'])} | {f(st['p75'])} | {f(st['p90'])} | {st['abs_gt_1']:.3f} | {st['right_gt_075']:.3f} "
            f"| {st['left_lt_m075']:.3f} | {st['no_lane_3m']:.3f} | {f(st['err_median_deg'], 1)} "
            f"| {st['abs_err_gt_10deg']:.3f} | {f(st['curb_gap_median'])} | {st['curb_gap_lt_025']:.3f} |")


def expert_paths(starts: list[tuple[str, np.ndarray, int]], preset: str = "cpu") -> list[np.ndarray]:
    """The expert's simulation-step positions (1 + calls * substeps, 2) from every (town, start pose,
    calls): one batch over all towns, one call per jitted scan so that the env's per-substep
    positions can be read after every call."""
    from vanderer_jax.config import get_preset
    from vanderer_jax.data import collect, expert
    from vanderer_jax.data.planner import RoadGraph

    env_cfg = get_preset(preset).env
    names = sorted({t for t, _, _ in starts})
    env = collect.make_env(names, env_cfg)
    objs = [towns.get_town(t) for t in names]
    ecfg = expert.ExpertConfig()
    calls = max(c for _, _, c in starts)
    tidx = np.array([names.index(t) for t, _, _ in starts], np.int32)
    poses = np.stack([p for _, p, _ in starts]).astype(np.float32)
    routes = expert.plan_routes(objs, [RoadGraph.from_town(o) for o in objs], tidx, poses,
                                expert.route_length_needed(calls, env_cfg, ecfg), np.random.default_rng(0), ecfg)
    fs = expert.init_follow(expert.reset_at_batch(env, jax.numpy.asarray(poses), jax.numpy.asarray(tidx)))
    path = [poses[:, None, :2]]
    for _ in tqdm(range(calls), desc="expert drives", unit="call"):
        fs, _rec = expert.follow_jit(env, routes, fs, 1, ecfg)
        path.append(np.asarray(fs.env_state.info["substep_xy"]))
    path = np.concatenate(path, axis=1).astype(np.float64)
    sub = env_cfg.substeps
    return [path[b, :1 + c * sub] for b, (_, _, c) in enumerate(starts)]


def _self_check():
    """A straight lane along +x: points 1 m to its right (y = -1) read +1.0; driving against the
    lane finds no lane; a 10-degree right turn reads +10. Start poses (on lane centres) read 0."""
    p = towns._resample(np.array([[0.0, 0.0], [100.0, 0.0]]), LANE_STEP_M)
    t = towns._tangents(p)
    xy = np.stack([np.linspace(10, 90, 50), np.full(50, -1.0)], 1)
    a = math.radians(-10.0)
    head = np.tile([math.cos(a), math.sin(a)], (50, 1))
    idx, dist, off, err = match(xy, head, p, t)
    assert np.allclose(off, 1.0, atol=1e-6) and np.allclose(err, 10.0, atol=1e-4), (off, err)
    idx, dist, _, _ = match(xy, -head, p, t)
    assert np.all(idx == -1) and np.all(np.isinf(dist))
    town = towns.get_town("town03")
    pts, tan, _ = lane_points(town)
    poses = town.start_poses(0, 32).astype(np.float64)
    idx, dist, off, err = match(poses[:, :2], np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], 1), pts, tan)
    assert np.all(idx >= 0) and np.abs(off).max() < 0.05 and np.abs(err).max() < 3.0, (off, err)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", default=os.path.join(HERE, "results", "runs_cpu_300_ddim"),
                   help="sweep folder of per-run JSON files")
    p.add_argument("--methods", default="random,vanderer", help="run_id prefixes (method[_cost])")
    p.add_argument("--expert", action="store_true",
                   help="add the expert's drives from the first method's start poses (row 'expert')")
    args = p.parse_args(argv)
    _self_check()
    from _common import unpack_runs

    unpack_runs(args.runs)
    folder = os.path.basename(os.path.normpath(args.runs))
    lanes = {}
    tables = {"open road": [], "approach (last 30 m before a junction)": [], "approach by exit taken": []}
    payload = {"runs": folder, "methods": {}}
    tracks: dict[str, list] = {}  # method -> [(town, start pose, calls, positions)]
    for method in [m for m in args.methods.split(",") if m]:
        for f in sorted(glob.glob(os.path.join(args.runs, f"{method}_town0*_s*.json"))):
            with open(f) as fh:
                res = json.load(fh)
            if not res.get("trace") or res.get("method") != method.split("_")[0]:
                continue
            start = np.asarray(res["trace"]["start_pose"], np.float64)
            pos = np.asarray(res["trace"]["positions"], np.float64)
            tracks.setdefault(method, []).append((res["town"], start, len(pos) // res["config"]["env"]["substeps"],
                                                  np.concatenate([start[None, :2], pos])))
    if args.expert and tracks:
        first = next(iter(tracks.values()))
        paths = expert_paths([(t, s, c) for t, s, c, _ in first])
        tracks["expert"] = [(t, s, c, xy) for (t, s, c, _), xy in zip(first, paths)]
    for method, runs in tracks.items():
        by_town: dict[str, list] = {}
        for town_name, _, _, xy in runs:
            town = towns.get_town(town_name)
            if town.name not in lanes:
                lanes[town.name] = lane_points(town)
            by_town.setdefault(town.name, []).append(run_samples(xy, town, lanes[town.name]))
        out = payload["methods"][method] = {"runs": {t: len(v) for t, v in by_town.items()}}
        for town in sorted(by_town) + ["pooled"]:
            r = concat(sum(by_town.values(), []) if town == "pooled" else by_town[town])
            st_open, st_app = stats(r), stats(subset(r, r["exit"] != ""))
            out[town] = {"open_road": st_open, "approach": st_app}
            tables["open road"].append(row(method, town, st_open))
            tables["approach (last 30 m before a junction)"].append(row(method, town, st_app))
            if town == "pooled":
                out[town]["approach_by_exit"] = {}
                for c in CLASSES:
                    st = stats(subset(r, r["exit"] == c))
                    out[town]["approach_by_exit"][c] = st
                    tables["approach by exit taken"].append(row(method, f"pooled, then {c}", st))
    if not payload["methods"]:
        raise SystemExit(f"no runs in {args.runs} for {args.methods}")
    lines = [f"# Lateral offsets from the lane centre in `{folder}`", "",
             f"`python experiments/lane_offsets.py --runs {os.path.relpath(args.runs)} --methods {args.methods}{' --expert' * args.expert}`", "",
             f"Every simulation-step position farther than node_radius + {DISC_MARGIN_M:.0f} m from every node, "
             f"matched to the nearest lane centre point (lanes at {LANE_STEP_M} m) among lanes within "
             f"{MATCH_DEG:.0f} deg of the car's heading. Offsets in metres, + = right of the lane centre in the "
             f"driving direction (towards the right curb). 'samples': all open-road samples; the offset and "
             f"heading columns use those with a same-direction lane within {MATCH_M:.0f} m, 'no lane <=3 m' is the "
             f"share without one (wrong side of the road / off the lanes). 'abs>1.0', '>+0.75', '<-0.75': shares "
             f"of matched samples. Heading error + = turned right of the lane tangent. 'curb gap': on rightmost "
             f"lanes, the metres between the car's collision stadium (4.2 x 1.8 m) and the right curb, "
             f"1.75 - 0.9 - offset - 1.2 |sin err| (0.85 m at offset 0, 0.10 m at +0.75); 'gap<0.25': its share "
             f"below 0.25 m. Approach: the last {APPROACH_M:.0f} m before entering a junction disc (junctions "
             f"with >= 3 roads) the car then passes through (experiments/junction_passes.py), and split by "
             f"the exit taken (pooled over towns).", ""]
    for name, rows in tables.items():
        lines += [f"## {name}", "", HEADER, "|" + "---|" * 17] + rows + [""]
    write_results(os.path.join(os.path.dirname(os.path.normpath(args.runs)), f"lane_offsets_{folder.removeprefix('runs_')}"),
                  payload, "\n".join(lines))


if __name__ == "__main__":
    main()
