"""Does the plan CEM executes lie among the candidates it scored? (from finished runs, no rerun)

Under CEM the executed plan is a fresh sample from the refit noise distribution, as the paper
has it, not one of the scored candidates (`vanderer_jax/guidance/vanderer.py`, `execute`). For
every guided call of a sweep's VANDERER runs (their `decisions.npz`: candidates' end points and
the executed plan, both in the car's frame at the call) this measures how far the executed plan's end lies from the nearest candidate's end: a
large distance is a plan that no candidate resembled, which guidance never scored.

    python experiments/executed_vs_candidates.py --from-runs experiments/results/runs_cpu_full_v9
"""

from __future__ import annotations

import glob
import os

import numpy as np

from _common import parser, result_file, unpack_runs, write_text


def executed_offsets(decisions) -> np.ndarray:
    """Per guided call (every candidate scored): the distance (m) from the executed plan's last
    waypoint to the nearest candidate's end point."""
    scored = np.asarray(decisions["guided"], bool) & np.isfinite(decisions["scores"]).all(axis=1)
    ends = np.asarray(decisions["cand_end"], np.float64)[scored]  # (calls, N, 2)
    executed = np.asarray(decisions["executed"], np.float64)[scored][:, -1]  # (calls, 2)
    if not len(ends):
        return np.zeros(0)
    return np.linalg.norm(ends - executed[:, None], axis=-1).min(axis=1)


def table(folder: str, towns: list[str], far_m: tuple[float, ...] = (5.0, 10.0)) -> str:
    head = " | ".join(f"share > {f:g} m" for f in far_m)
    lines = [f"Executed plan against the candidates CEM scored, guided calls of the VANDERER runs in "
             f"`{os.path.basename(os.path.normpath(folder))}`: distance from the executed plan's end to "
             "the nearest candidate's end (car frame at the call)", "",
             f"| town | runs | guided calls | median (m) | {head} |", "|---|---|---|---|" + "---|" * len(far_m)]
    for town in towns:
        files = sorted(glob.glob(os.path.join(folder, f"vanderer_{town}_s*.decisions.npz")))
        if not files:
            continue
        d = np.concatenate([executed_offsets(np.load(f)) for f in files])
        if not len(d):
            lines.append(f"| {town} | {len(files)} | 0 | n/a |" + " n/a |" * len(far_m))
            continue
        shares = " | ".join(f"{np.mean(d > f):.3f}" for f in far_m)
        lines.append(f"| {town} | {len(files)} | {len(d)} | {np.median(d):.2f} | {shares} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = parser(__doc__.splitlines()[0])
    p.add_argument("--from-runs", required=True, metavar="DIR", help="a sweep's runs folder")
    args = p.parse_args(argv)
    if not os.path.isdir(args.from_runs):
        p.error(f"no runs folder {args.from_runs}")
    unpack_runs(args.from_runs)
    write_text(result_file(args, "executed_vs_candidates", "md"), table(args.from_runs, args.towns.split(",")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
