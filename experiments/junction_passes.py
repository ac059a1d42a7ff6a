"""Which exits does the car take at junctions in finished runs? (numpy over stored trajectories)

For every run JSON of a sweep folder (`<method>_townXX_sN.json`, positions at every simulation
step), every pass through a junction with at least three roads is found (the car enters the disc
of radius node_radius + 2 m around the node and leaves it), and classified by the signed angle
between the way in (the node seen from the car's position 10 m before the disc) and the way out
(the car's position 10 m after it, seen from the node): left (> 35 degrees), right (< -35),
U-turn (|angle| > 145), else straight. Passes at the very start or end of a run (no 10 m either
side) are skipped. 'offered' is the share of each class among the roads the junction offers from
the way in (the direction to each neighbouring node), averaged over passes: a uniform choice.

Where the runs record the steps each call spent in collision (`trace.contact_steps`), the passes
are also split by whether the car was in contact with anything (a curb) during a call between
10 m before the junction and its way out of it: a car that slides along the right-hand curb is
led round the corner by it.

    python experiments/junction_passes.py --runs experiments/results/runs_cpu_300_ddim --methods random,vanderer
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from vanderer_jax.env import towns  # noqa: E402

CLASSES = ("left", "straight", "right", "U-turn")
DISC_MARGIN_M = 2.0
PROBE_M = 10.0
STRAIGHT_DEG, UTURN_DEG = 35.0, 145.0


def classify(angle_deg: float) -> str:
    if abs(angle_deg) > UTURN_DEG:
        return "U-turn"
    if abs(angle_deg) < STRAIGHT_DEG:
        return "straight"
    return "left" if angle_deg > 0 else "right"


def signed_angle(a, b) -> float:
    return math.degrees(math.atan2(a[0] * b[1] - a[1] * b[0], a @ b))


def arclength(xy):
    return np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])


def passes(xy: np.ndarray, town, contact: np.ndarray | None = None) -> list[dict]:
    """Junction passes of one trajectory (S, 2); `contact` (S,) bool: the car was in collision
    during the call that drove to that point (each pass then says whether it touched)."""
    nodes = np.asarray(town.nodes, np.float64)
    radius = np.asarray(town.node_radius, np.float64)
    deg = np.bincount(np.asarray(town.edges).ravel(), minlength=len(nodes))
    nbrs = [[] for _ in nodes]
    for a, b in np.asarray(town.edges):
        nbrs[a].append(b)
        nbrs[b].append(a)
    s = arclength(xy)
    out = []
    for j in np.flatnonzero(deg >= 3):
        inside = np.hypot(*(xy - nodes[j]).T) < radius[j] + DISC_MARGIN_M
        if not inside.any():
            continue
        edges = np.flatnonzero(np.diff(inside.astype(np.int8)))
        starts = list(edges[inside[edges + 1]] + 1)
        ends = list(edges[~inside[edges + 1]] + 1)
        if inside[0]:
            starts = [0] + starts
        for a in starts:
            later = [e for e in ends if e > a]
            if not later or a == 0:
                continue
            b = later[0]
            i0 = np.searchsorted(s, s[a] - PROBE_M)
            i1 = np.searchsorted(s, s[b] + PROBE_M)
            if s[a] - s[0] < PROBE_M or i1 >= len(xy):
                continue
            way_in = nodes[j] - xy[i0]
            way_out = xy[i1] - nodes[j]
            if np.linalg.norm(way_in) < 1e-6 or np.linalg.norm(way_out) < 1e-6:
                continue
            way_in, way_out = way_in / np.linalg.norm(way_in), way_out / np.linalg.norm(way_out)
            roads = [nodes[k] - nodes[j] for k in nbrs[j]]
            offered = [classify(signed_angle(way_in, r / np.linalg.norm(r))) for r in roads]
            offered = [c for c in offered if c != "U-turn"]
            row = {"node": int(j), "substep": int(a), "class": classify(signed_angle(way_in, way_out)),
                   "offered": offered}
            if contact is not None:
                row["in_contact"] = bool(np.any(contact[i0:b + 1]))
            out.append(row)
    return sorted(out, key=lambda r: r["substep"])


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", required=True, help="sweep folder of per-run JSON files")
    p.add_argument("--methods", default="random,vanderer", help="run_id prefixes (method[_cost])")
    p.add_argument("--out", default=None, help="markdown path (default: <runs>/../junction_passes_<folder>.md)")
    args = p.parse_args(argv)
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from _common import unpack_runs

    unpack_runs(args.runs)  # a shipped folder's runs come packed as <folder>.txz
    lines = [f"# Junction exits taken in `{os.path.basename(os.path.normpath(args.runs))}`", "",
             "Passes through junctions with >= 3 roads, classified by the angle between the way in and the way "
             f"out (straight: < {STRAIGHT_DEG:.0f} deg, U-turn: > {UTURN_DEG:.0f} deg). 'offered': the share of each "
             "class among the roads the junctions offer from the way in (a uniform choice).", "",
             "| method | town | runs | passes | left | straight | right | U-turn | offered left / straight / right |",
             "|---|---|---|---|---|---|---|---|---|"]
    found, split_rows = False, []
    for method in [m for m in args.methods.split(",") if m]:
        files = sorted(glob.glob(os.path.join(args.runs, f"{method}_town0*_s*.json")))
        by_town: dict[str, list] = {}
        nruns: dict[str, int] = {}
        for f in files:
            with open(f) as fh:
                res = json.load(fh)
            if not res.get("trace") or res.get("method") != method.split("_")[0]:
                continue
            xy = np.asarray(res["trace"]["positions"], np.float64)
            xy = np.concatenate([np.asarray(res["trace"]["start_pose"][:2])[None], xy])
            contact = None
            if "contact_steps" in res["trace"]:  # per call -> per position (the start: no contact)
                per_call = np.asarray(res["trace"]["contact_steps"]) > 0
                contact = np.concatenate([[False], np.repeat(per_call, (len(xy) - 1) // len(per_call))])
            by_town.setdefault(res["town"], []).extend(passes(xy, towns.get_town(res["town"]), contact))
            nruns[res["town"]] = nruns.get(res["town"], 0) + 1
        for town in sorted(by_town) + (["pooled"] if by_town else []):
            ps = sum(by_town.values(), []) if town == "pooled" else by_town[town]
            if not ps:
                continue
            found = True
            share = {c: np.mean([q["class"] == c for q in ps]) for c in CLASSES}
            off = {c: np.mean([q["offered"].count(c) / max(len(q["offered"]), 1) for q in ps])
                   for c in ("left", "straight", "right")}
            n = sum(nruns.values()) if town == "pooled" else nruns[town]
            lines.append(f"| {method} | {town} | {n} | {len(ps)} | {share['left']:.2f} | {share['straight']:.2f} "
                         f"| {share['right']:.2f} | {share['U-turn']:.2f} | {off['left']:.2f} / {off['straight']:.2f} "
                         f"/ {off['right']:.2f} |")
        split = [q for q in sum(by_town.values(), []) if "in_contact" in q]
        if split:
            split_rows.append((method, split))
    if not found:
        raise SystemExit(f"no junction passes in {args.runs} for {args.methods}")
    if split_rows:
        lines += ["", "Pooled over towns, by whether the car touched anything (a curb) from 10 m before the "
                  "junction to its way out:", "",
                  "| method | in contact | passes | left | straight | right | U-turn |", "|---|---|---|---|---|---|---|"]
        for method, ps in split_rows:
            for flag in (True, False):
                qs = [q for q in ps if q["in_contact"] == flag]
                if qs:
                    sh = {c: np.mean([q["class"] == c for q in qs]) for c in CLASSES}
                    lines.append(f"| {method} | {'yes' if flag else 'no'} | {len(qs)} | {sh['left']:.2f} "
                                 f"| {sh['straight']:.2f} | {sh['right']:.2f} | {sh['U-turn']:.2f} |")
    out = args.out or os.path.join(os.path.dirname(os.path.normpath(args.runs)),
                                   f"junction_passes_{os.path.basename(os.path.normpath(args.runs))}.md")
    with open(out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
