"""Table I: NoMaD, DP-RND, NoMaD*, VANDERER (default and literal cost) x 5 towns x 10 start poses.

    python experiments/table1.py --preset cpu --processes 2     # the paper's protocol on a 2-core CPU
    python experiments/table1.py --preset cpu --only random,vanderer --processes 2
    python experiments/table1.py --preset paper                 # on the GPU (one batch per row)

The protocol (experiments/_common.py): every run drives the paper's distance (3.9 km; 1.97 km in
town02) from start poses 0..9, the same for every method. Area (m^2) and APL (m) per town, mean ±
std over start poses; PF averaged over towns; then every row paired against NoMaD* and against
NoMaD (same town and start pose) per town and pooled, with standard errors and wins; then the
area at 25 / 50 / 75 / 100 % of the distance. Resumable: each run is its own JSON in the runs
folder; a rerun skips finished runs (`--force` redoes them); `--processes 2` runs one run at a
time per core.
"""

from _common import fmt, group, label, mean_std, parser, result_file, sweep, write_text

import numpy as np

METHODS = [("nomad", None), ("rnd", None), ("random", None), ("vanderer", None), ("vanderer", "paper")]
ORACLES = [("oracle_wm", None), ("oracle_novelty", None)]
# not in the paper: does guidance help a better policy? VANDERER's CEM + VCM over NoMaD's noise
EXTRAS = [("vanderer_nomad", None)]


def table(results, methods, towns):
    # the contact share beside PF (PF counts a contact once however long it lasts); runs made
    # before the env recorded it have none
    head = ("| Method | Avg PF (%) | Avg contact share (%) | "
            + " | ".join(f"{t} Area | {t} APL" for t in towns) + " |")
    sep = "|" + "---|" * (3 + 2 * len(towns))
    lines = [head, sep]
    for m, c in methods:
        pf, contact, cells = [], [], []
        for t in towns:
            rs = group(results, m, c, t)
            pf += [r["metrics"]["pf_percent"] for r in rs]
            contact += [r["metrics"].get("contact_percent", float("nan")) for r in rs]
            cells.append(fmt(mean_std([r["metrics"]["area_m2"] for r in rs])))
            cells.append(fmt(mean_std([r["metrics"]["apl_m"] for r in rs]), 2))
        cs = "not recorded" if contact and np.isnan(contact).any() else fmt(mean_std(contact), 1)
        lines.append(f"| {label(m, c)} | {fmt(mean_std(pf), 3)} | {cs} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _se(v):
    return float(np.std(v, ddof=1) / np.sqrt(len(v))) if len(v) > 1 else float("nan")


def paired_table(results, methods, towns, ref=("random", None)):
    """Area and APL of each row minus the reference row's in the SAME (town, start pose): the runs
    share start poses, so the pairing removes most of the between-start variance that the
    per-town std above carries. Per town and pooled over towns: pairs, mean difference, its
    standard error, relative to the reference's mean area, and wins (area)."""
    refs = {(t, r["seed"]): r["metrics"] for t in towns for r in group(results, *ref, t)}
    lines = [f"Paired against {label(*ref)} (same town and start pose):", "",
             "| Method | town | pairs | mean area difference (m^2) | s.e. | relative | wins | mean APL difference (m) | s.e. |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m, c in methods:
        if (m, c) == ref:
            continue
        by_town = {t: [(r["metrics"], refs[(t, r["seed"])]) for r in group(results, m, c, t)
                       if (t, r["seed"]) in refs] for t in towns}
        rows = list(by_town.items()) + ([("pooled", sum(by_town.values(), []))] if len(towns) > 1 else [])
        for t, pairs in rows:
            if not pairs:
                lines.append(f"| {label(m, c)} | {t} | 0 | not run | | | | | |")
                continue
            d = np.asarray([a["area_m2"] - b["area_m2"] for a, b in pairs])
            a = np.asarray([x["apl_m"] - y["apl_m"] for x, y in pairs])
            base = np.mean([b["area_m2"] for _, b in pairs])
            name = f"**{t}**" if t == "pooled" else t
            lines.append(f"| {label(m, c)} | {name} | {len(d)} | {d.mean():+.0f} | {_se(d):.0f} | "
                         f"{100 * d.mean() / base:+.1f} % | {int((d > 0).sum())}/{len(d)} | {a.mean():+.2f} | {_se(a):.2f} |")
    return "\n".join(lines) + "\n"


def protocol_line(results) -> str:
    """What the runs are: their distance budgets (or call counts), start poses, machines."""
    if not results:
        return "No finished runs.\n\n"
    budgets = sorted({(r["town"], r.get("distance_budget_m"), r["policy_calls"]) for r in results})
    length = ", ".join(f"{t} {b / 1000:.2f} km (cap {c} calls)" if b else f"{t} {c} calls" for t, b, c in budgets)
    seeds = sorted({r["seed"] for r in results})
    machines = sorted({r.get("machine", "?") for r in results})
    return (f"Runs: {length}; start poses {seeds[0]}..{seeds[-1]} ({len(results)} runs); "
            f"machine {', '.join(machines)}.\n\n")


FRACTIONS = (0.25, 0.5, 0.75, 1.0)


def at_fraction(res: dict, q: float) -> tuple[float, float]:
    """(area m^2, APL m) of a run when it had driven `q` of its distance budget (of its calls,
    for a fixed-call run): the first call at or past it."""
    tr = res["trace"]
    area, length = np.asarray(tr["area_m2"]), np.asarray(tr["path_length_m"])
    budget = res.get("distance_budget_m")
    if budget:
        past = np.nonzero(length >= q * budget)[0]
        i = past[0] if len(past) else len(length) - 1
    else:
        i = max(0, int(np.ceil(q * len(length))) - 1)
    return float(area[i]), float(area[i] / max(length[i], 1e-6))


def progress_table(results, methods, towns):
    """Mean area over start poses at 25 / 50 / 75 / 100 % of the distance (the paper's Fig. 6 from
    the same runs), per town; and how many runs reached the distance before their call cap."""
    head = "| Method | town | runs | reached | " + " | ".join(f"area @ {int(100 * q)} %" for q in FRACTIONS) + " |"
    lines = ["Explored area along the run (mean ± std over start poses):", "", head,
             "|" + "---|" * (4 + len(FRACTIONS))]
    for m, c in methods:
        for t in towns:
            rs = group(results, m, c, t)
            if not rs:
                continue
            reached = sum(1 for r in rs if not r.get("distance_budget_m")
                          or r["metrics"]["path_length_m"] >= r["distance_budget_m"])
            cells = [fmt(mean_std([at_fraction(r, q)[0] for r in rs])) for q in FRACTIONS]
            lines.append(f"| {label(m, c)} | {t} | {len(rs)} | {reached}/{len(rs)} | " + " | ".join(cells) + " |")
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
               protocol_line(res) + table(res, methods, towns) + "\n" + paired_table(res, methods, towns)
               + "\n" + paired_table(res, methods, towns, ref=("nomad", None))
               + "\n" + progress_table(res, methods, towns))
