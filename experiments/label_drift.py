"""What do a data folder's policy labels teach about the lane offset? (numpy over collected drives)

For every label window (the current frame and the next 8 policy calls of one drive) whose poses
lie on the open road (data/recovery.py: a same-direction lane within 3 m, away from junction
discs), the lateral offset from the lane centre now (o_0) and at each future waypoint (o_k):
the slope of o_k on o_0 (how much of the offset the label keeps k calls ahead), the residual std
(the drift a policy learns to sample) and the mean |o_k| / |o_0| where |o_0| > 0.3 m. With
`--recovery-length M` the same for the recovery labels the trainer would use instead.

    python experiments/label_drift.py --data data/cpu_collect_n0.3 --recovery-length 5
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, HERE)
os.environ.setdefault("JAX_PLATFORMS", "cpu")

from _junctions import write_results  # noqa: E402
from vanderer_jax.data import dataset as ds  # noqa: E402
from vanderer_jax.data import recovery  # noqa: E402
from vanderer_jax.env import towns  # noqa: E402

HORIZON = 8
FAR_M = 0.3


def window_offsets(d: ds.ExpertData, futures: np.ndarray) -> np.ndarray:
    """(W, H+1) lane offsets of the label windows that lie wholly on the open road."""
    idx = ds.window_index(d.drive, d.step, 1, HORIZON)
    out = []
    for tid, name in enumerate(d.town_names):
        sel = idx[d.town[idx] == tid]
        if not len(sel):
            continue
        town = towns.get_town(name)
        w = futures[sel].reshape(-1, 3).astype(np.float64)
        ok, off, _ = recovery.open_road_offsets(w, town)
        ok, off = ok.reshape(len(sel), HORIZON + 1), off.reshape(len(sel), HORIZON + 1)
        out.append(off[ok.all(1)])
    return np.concatenate(out)


def table(off: np.ndarray) -> list[str]:
    o0 = off[:, 0]
    far = np.abs(o0) > FAR_M
    lines = ["| calls ahead k | slope of o_k on o_0 | residual std (m) | mean abs(o_k) / abs(o_0), abs(o_0) > 0.3 m |",
             "|---|---|---|---|"]
    x = o0 - o0.mean()
    for k in range(1, HORIZON + 1):
        y = off[:, k]
        slope = float((x * (y - y.mean())).sum() / (x * x).sum())
        res = y - y.mean() - slope * x
        lines.append(f"| {k} | {slope:.3f} | {res.std():.3f} | {np.abs(y[far]).mean() / np.abs(o0[far]).mean():.3f} |")
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True, help="a collected data folder (vanderer collect / cpu_train)")
    p.add_argument("--split", default="all", choices=("all", "train", "val"))
    p.add_argument("--recovery-length", type=float, default=0.0, metavar="M")
    p.add_argument("--out", default=None, help="results path without extension (default experiments/results/label_drift_<folder>)")
    args = p.parse_args(argv)
    d = ds.load_expert_data(args.data, split=args.split)
    n = len(d)
    driven = d.poses[np.minimum(np.arange(n)[:, None] + np.arange(HORIZON + 1)[None], n - 1)]
    folder = os.path.basename(os.path.normpath(args.data))
    lines = [f"# What the labels of `{folder}` teach about the lane offset", "",
             f"`python experiments/label_drift.py --data {args.data}"
             + (f" --recovery-length {args.recovery_length:g}" if args.recovery_length else "") + "`; "
             f"{n} frames ({args.split}); label windows of {HORIZON} calls that lie wholly on the open road.", ""]
    off = window_offsets(d, driven)
    lines += [f"## The driven poses ({len(off)} windows, std of o_0 {off[:, 0].std():.3f} m)", ""] + table(off) + [""]
    result = {"frames": n, "driven_windows": int(len(off))}
    if args.recovery_length:
        fut, rel = recovery.recovery_futures(d.poses, d.drive, d.step, d.town, d.town_names, HORIZON,
                                             args.recovery_length)
        off = window_offsets(d, fut)
        lines += [f"## Recovery labels, length {args.recovery_length:g} m ({len(off)} windows; "
                  f"{rel.mean():.1%} of all frames' windows relabelled)", ""] + table(off) + [""]
        result["relabelled_share"] = float(rel.mean())
    out = args.out or os.path.join(HERE, "results", f"label_drift_{folder.removeprefix('cpu_collect_')}")
    write_results(out, result, "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
