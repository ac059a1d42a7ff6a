"""Fig. 6: APL against simulation steps for random (NoMaD*), greedy and VANDERER, per town,
with bands of ± one std over seeds."""

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from _common import HERE, group, label, parser, sweep

METHODS = [("random", None), ("greedy", None), ("vanderer", None)]

if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--oracles", action="store_true")
    args = p.parse_args()
    methods = METHODS + ([("oracle_wm", None), ("oracle_novelty", None)] if args.oracles else [])
    res = sweep(args, methods)
    towns = args.towns.split(",")
    fig, axes = plt.subplots(1, len(towns), figsize=(4 * len(towns), 3.4), squeeze=False)
    for ax, t in zip(axes[0], towns):
        for m, c in methods:
            rs = group(res, m, c, t)
            if not rs:
                continue
            area = np.array([r["trace"]["area_m2"] for r in rs])
            length = np.array([r["trace"]["path_length_m"] for r in rs])
            apl = area / np.maximum(length, 1e-6)
            sub = rs[0]["config"]["env"]["substeps"]
            steps = (np.arange(apl.shape[1]) + 1) * sub
            mu, sd = apl.mean(0), apl.std(0)
            ax.plot(steps, mu, label=label(m, c))
            ax.fill_between(steps, mu - sd, mu + sd, alpha=0.2)
        ax.set_title(t)
        ax.set_xlabel("simulation steps")
        ax.set_ylabel("APL (m)")
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    out = os.path.join(HERE, "results", f"apl_vs_steps_{args.preset}.png")
    fig.savefig(out, dpi=110)
    print(f"wrote {out}")
