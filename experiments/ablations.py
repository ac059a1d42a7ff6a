"""Table II (town01, 3 seeds): w/o diffusion policy, w/o fast reciprocal matching, ours; plus
the wall time of one policy call of each (the paper reports w/o DP ~4x slower).

    python experiments/ablations.py --preset cpu --calls 100 --group-towns
    python experiments/ablations.py --preset cpu --calls 100 --group-towns --towns all --only no_frm

Two time columns: the guided-step latency of each method measured here, one environment, in this
one process (comparable across rows), and the sweep's wall time per environment-call of the
group the runs ran in (groups differ in size, machine load and session, so only a rough check).
"""

from _common import TOWNS, fmt, group, label, mean_std, parser, result_file, step_latency, sweep, write_text

METHODS = [("no_dp", None), ("no_frm", None), ("vanderer", None)]

if __name__ == "__main__":
    p = parser(__doc__)
    p.set_defaults(towns="town01")
    p.add_argument("--only", default=None, help="run only these methods (comma list); the table shows all finished runs")
    p.add_argument("--latency-repeats", type=int, default=5, help="timed guided steps per method (0: skip)")
    args = p.parse_args()
    if args.towns == "all":
        args.towns = ",".join(TOWNS)
    towns = args.towns.split(",")
    if args.only:
        keys = {m: (m, c) for m, c in METHODS}
        unknown = [k for k in args.only.split(",") if k not in keys]
        if unknown:
            raise SystemExit(f"--only: unknown methods {unknown}; choose from {sorted(keys)}")
        sweep(args, [keys[k] for k in args.only.split(",")])
        args.report_only = True
    res = sweep(args, METHODS)
    lat = {}
    if args.latency_repeats > 0:
        from vanderer_jax.config import get_preset

        base = get_preset(args.preset)
        for m, _ in METHODS:
            lat[m] = step_latency(base.replace(guidance={"strategy": m}), args.latency_repeats)
            print(f"{m}: guided step {lat[m] * 1e3:.1f} ms", flush=True)
    lines = ["| Method | " + " | ".join(f"{t} Area | {t} APL | {t} PF (%)" for t in towns)
             + " | guided step, 1 env, this run (ms) | sweep s per env-call (envs in group) |",
             "|---|" + "---|---|---|" * len(towns) + "---|---|"]
    for m, c in METHODS:
        cells, secs, sizes = [], [], set()
        for t in towns:
            rs = group(res, m, c, t)
            cells += [fmt(mean_std([r["metrics"]["area_m2"] for r in rs])),
                      fmt(mean_std([r["metrics"]["apl_m"] for r in rs]), 2),
                      fmt(mean_std([r["metrics"]["pf_percent"] for r in rs]), 2)]
            for r in rs:
                envs = int(r.get("seeds_in_group") or 1)
                secs.append(r["seconds_per_call"] / envs)
                sizes.add(envs)
        t_step = f"{lat[m] * 1e3:.0f}" if m in lat else "not measured"
        t_sweep = f"{mean_std(secs)[0]:.2f} ({'/'.join(map(str, sorted(sizes)))})" if secs else "not run"
        lines.append(f"| {label(m, c)} | " + " | ".join(cells) + f" | {t_step} | {t_sweep} |")
    note = (f"\n{args.preset} preset, {args.calls or 'default'} policy calls, seeds {args.seeds}; latency "
            f"median of {args.latency_repeats} calls after a warm-up, random nets of the preset's sizes, "
            "full database.\n")
    write_text(result_file(args, "ablations", "md"), "\n".join(lines) + "\n" + note)
