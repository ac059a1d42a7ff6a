"""Table II (town01, 3 seeds): w/o diffusion policy, w/o fast reciprocal matching, ours; plus
wall time per policy call of each (the paper reports w/o DP ~4x slower)."""

import os

from _common import HERE, fmt, group, label, mean_std, parser, sweep, write_text

METHODS = [("no_dp", None), ("no_frm", None), ("vanderer", None)]

if __name__ == "__main__":
    p = parser(__doc__)
    p.set_defaults(towns="town01")
    args = p.parse_args()
    res = sweep(args, METHODS)
    lines = ["| Method | " + " | ".join(f"{t} Area | {t} APL | {t} PF (%)" for t in args.towns.split(","))
             + " | s / policy call (whole sweep group) |", "|---|" + "---|---|---|" * len(args.towns.split(",")) + "---|"]
    for m, c in METHODS:
        cells, secs = [], []
        for t in args.towns.split(","):
            rs = group(res, m, c, t)
            cells += [fmt(mean_std([r["metrics"]["area_m2"] for r in rs])),
                      fmt(mean_std([r["metrics"]["apl_m"] for r in rs]), 2),
                      fmt(mean_std([r["metrics"]["pf_percent"] for r in rs]), 2)]
            secs += [r["seconds_per_call"] for r in rs]
        lines.append(f"| {label(m, c)} | " + " | ".join(cells) + f" | {mean_std(secs)[0]:.3f} |")
    write_text(os.path.join(HERE, "results", f"ablations_{args.preset}.md"), "\n".join(lines) + "\n")
