"""Table I: NoMaD, DP-RND, NoMaD*, VANDERER (default and literal cost) x 5 towns x 3 seeds.

    python experiments/table1.py --preset cpu     # CPU preset
    python experiments/table1.py --preset paper   # on the GPU

Area (m^2) and APL (m) per town, mean ± std over seeds; PF averaged over towns. Resumable: each
run is its own JSON in the runs folder; a rerun skips finished runs (`--force` redoes them).
"""

from _common import fmt, group, label, mean_std, parser, result_file, sweep, write_text

import numpy as np

METHODS = [("nomad", None), ("rnd", None), ("random", None), ("vanderer", None), ("vanderer", "paper")]
ORACLES = [("oracle_wm", None), ("oracle_novelty", None)]
# not in the paper: does guidance help a better policy? VANDERER's CEM + VCM over NoMaD's noise
EXTRAS = [("vanderer_nomad", None)]


def table(results, methods, towns):
    head = "| Method | Avg PF (%) | " + " | ".join(f"{t} Area | {t} APL" for t in towns) + " |"
    sep = "|" + "---|" * (2 + 2 * len(towns))
    lines = [head, sep]
    for m, c in methods:
        pf, cells = [], []
        for t in towns:
            rs = group(results, m, c, t)
            pf += [r["metrics"]["pf_percent"] for r in rs]
            cells.append(fmt(mean_std([r["metrics"]["area_m2"] for r in rs])))
            cells.append(fmt(mean_std([r["metrics"]["apl_m"] for r in rs]), 2))
        lines.append(f"| {label(m, c)} | {fmt(mean_std(pf), 3)} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def paired_table(results, methods, towns, ref=("random", None)):
    """Area and APL of each row minus the reference row's (NoMaD*) in the SAME (town, seed): the
    runs share start poses, so the pairing removes most of the between-start variance that the
    per-town std above carries. Mean and standard error over the pairs, and wins (area)."""
    refs = {(t, r["seed"]): r["metrics"] for t in towns for r in group(results, *ref, t)}
    lines = [f"Paired against {label(*ref)} (same town and start pose):", "",
             "| Method | pairs | mean area difference (m^2) | s.e. | relative | wins | mean APL difference (m) | s.e. |",
             "|---|---|---|---|---|---|---|---|"]
    base = np.mean([m["area_m2"] for m in refs.values()]) if refs else float("nan")
    for m, c in methods:
        if (m, c) == ref:
            continue
        pairs = [(r["metrics"], refs[(t, r["seed"])]) for t in towns for r in group(results, m, c, t)
                 if (t, r["seed"]) in refs]
        if not pairs:
            lines.append(f"| {label(m, c)} | 0 | not run | | | | | |")
            continue
        d = np.asarray([a["area_m2"] - b["area_m2"] for a, b in pairs])
        a = np.asarray([x["apl_m"] - y["apl_m"] for x, y in pairs])
        se = (lambda v: v.std(ddof=1) / np.sqrt(len(v)) if len(v) > 1 else float("nan"))
        lines.append(f"| {label(m, c)} | {len(d)} | {d.mean():+.0f} | {se(d):.0f} | {100 * d.mean() / base:+.1f} % "
                     f"| {int((d > 0).sum())}/{len(d)} | {a.mean():+.2f} | {se(a):.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--oracles", action="store_true", help="add the two diagnostic oracle rows")
    p.add_argument("--extras", action="store_true",
                   help="add the rows not in the paper (VANDERER's guidance on NoMaD's policy)")
    p.add_argument("--out", default=None,
                   help="the markdown table's path (default experiments/results/table1_<preset>.md; give "
                        "another with --runs for a second protocol, e.g. longer runs)")
    p.add_argument("--only", default=None,
                   help="run only these rows, e.g. 'rnd,vanderer,vanderer:paper' (the table still "
                        "shows every row from the finished runs)")
    args = p.parse_args()
    methods = METHODS + (ORACLES if args.oracles else []) + (EXTRAS if args.extras else [])
    if args.only:
        keys = {f"{m}:{c}" if c else m: (m, c) for m, c in METHODS + ORACLES + EXTRAS}
        unknown = [k for k in args.only.split(",") if k not in keys]
        if unknown:
            raise SystemExit(f"--only: unknown rows {unknown}; choose from {sorted(keys)}")
        sweep(args, [keys[k] for k in args.only.split(",")])
        args.report_only = True
    res = sweep(args, methods)
    towns = args.towns.split(",")
    write_text(args.out or result_file(args, "table1", "md"),
               table(res, methods, towns) + "\n" + paired_table(res, methods, towns)
               + ("\n" + paired_table(res, EXTRAS, towns, ref=("nomad", None)) if args.extras else ""))
