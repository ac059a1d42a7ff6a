"""Gradient guidance vs CEM at equal wall time.

Measures one guided step's latency for CEM (`vanderer`) and for gradient ascent on a smooth
novelty (`grad`); picks the number of gradient steps whose latency matches CEM's, then runs both
on the same towns and seeds and reports Area / APL and s per call.
"""

from _common import fmt, group, label, mean_std, parser, result_file, step_latency, sweep, write_text


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--grad-steps", type=int, default=None,
                   help="use this many ascent steps instead of matching CEM's latency here (e.g. to "
                        "add towns to a sweep matched earlier, on another machine or under another load)")
    args = p.parse_args()
    from vanderer_jax.config import get_preset

    base = get_preset(args.preset)
    t_cem = step_latency(base.replace(guidance={"strategy": "vanderer"}))
    best, t_grad = 1, None
    if args.grad_steps is not None:
        if args.grad_steps < 1:
            raise SystemExit(f"--grad-steps must be >= 1, got {args.grad_steps}")
        best = args.grad_steps
        t_grad = step_latency(base.replace(guidance={"strategy": "grad", "grad_steps": best}))
    else:
        for steps in (1, 2, 4, 8, 16):
            t = step_latency(base.replace(guidance={"strategy": "grad", "grad_steps": steps}))
            if t <= t_cem * 1.1:
                best, t_grad = steps, t
    print(f"CEM step {t_cem * 1e3:.1f} ms; grad with {best} steps {t_grad and t_grad * 1e3:.1f} ms")
    # the sweep uses the preset's grad_steps; pass the matched count through the preset
    import vanderer_jax.config as C

    orig = C.PRESETS[args.preset]
    C.PRESETS[args.preset] = lambda: orig().replace(guidance={"grad_steps": best})
    res = sweep(args, [("vanderer", None), ("grad", None)])
    lines = [f"CEM step {t_cem * 1e3:.1f} ms, gradient guidance with {best} ascent steps "
             f"{(t_grad or float('nan')) * 1e3:.1f} ms "
             f"({'set by --grad-steps' if args.grad_steps else 'equal wall time'})", "",
             "| Method | " + " | ".join(f"{t} Area | {t} APL" for t in args.towns.split(",")) + " |",
             "|---|" + "---|---|" * len(args.towns.split(","))]
    for m in ("vanderer", "grad"):
        cells = []
        for t in args.towns.split(","):
            rs = group(res, m, None, t)
            cells += [fmt(mean_std([r["metrics"]["area_m2"] for r in rs])),
                      fmt(mean_std([r["metrics"]["apl_m"] for r in rs]), 2)]
        lines.append(f"| {label(m, None)} | " + " | ".join(cells) + " |")
    write_text(result_file(args, "grad_vs_cem", "md"), "\n".join(lines) + "\n")
