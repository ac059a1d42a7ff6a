"""Fig. 6: APL against simulation steps for random (NoMaD*), greedy and VANDERER, per town,
with bands of ± one std over seeds. Runs with a distance budget (the default protocol) are drawn
against the distance driven instead: their calls differ, their distance does not."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from _common import group, label, parser, result_file, shrink_png, sweep

METHODS = [("random", None), ("greedy", None), ("vanderer", None)]

if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--oracles", action="store_true")
    args = p.parse_args()
    methods = METHODS + ([("oracle_wm", None), ("oracle_novelty", None)] if args.oracles else [])
    res = sweep(args, methods)
    towns = args.towns.split(",")
    # row 0: APL (the paper's Fig. 6); row 1: explored area, where the methods separate more visibly
    fig, axes = plt.subplots(2, len(towns), figsize=(4 * len(towns), 6.4), squeeze=False)
    for j, t in enumerate(towns):
        ax, ax_area = axes[0][j], axes[1][j]
        lo, hi, budget = np.inf, -np.inf, None
        for m, c in methods:
            rs = group(res, m, c, t)
            if not rs:
                continue
            area = np.array([r["trace"]["area_m2"] for r in rs])
            length = np.array([r["trace"]["path_length_m"] for r in rs])
            budget = rs[0].get("distance_budget_m")
            if budget:  # distance-budget runs: on a common grid of distance driven (runs' calls differ)
                steps = np.linspace(budget / 100, budget, 100)
                area = np.array([np.interp(steps, l, a) for l, a in zip(length, area)])
                length = np.broadcast_to(steps, area.shape)
            else:
                steps = (np.arange(area.shape[1]) + 1) * rs[0]["config"]["env"]["substeps"]
            apl = area / np.maximum(length, 1e-6)
            for a_, y in ((ax, apl), (ax_area, area)):
                mu, sd = y.mean(0), y.std(0)
                a_.plot(steps, mu, label=label(m, c))
                a_.fill_between(steps, mu - sd, mu + sd, alpha=0.15)
            # the first calls' APL is huge (the first view's area over a few metres driven):
            # scale the axis to the rest
            tail = apl[:, max(1, apl.shape[1] // 10):]
            lo, hi = min(lo, float((tail.mean(0) - tail.std(0)).min())), max(hi, float((tail.mean(0) + tail.std(0)).max()))
        if np.isfinite(lo):
            pad = 0.1 * (hi - lo + 1e-6)
            ax.set_ylim(lo - pad, hi + pad)
        ax.set_title(t)
        ax.set_ylabel("APL (m)")
        ax_area.set_xlabel("distance driven (m)" if budget else "simulation steps")
        ax_area.set_ylabel("area (m²)")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"APL and area vs simulation steps ({args.preset} preset, mean ± std over seeds)")
    fig.tight_layout()
    out = result_file(args, "apl_vs_steps", "png")
    fig.savefig(out, dpi=110)
    shrink_png(out)
    print(f"wrote {out}")
