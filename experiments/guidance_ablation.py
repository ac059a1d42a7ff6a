"""Fig. 5: VANDERER (CEM guidance) vs greedy selection of the most novel candidate, all towns."""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from _common import group, label, mean_std, parser, result_file, shrink_png, sweep, write_text

METHODS = [("greedy", None), ("vanderer", None)]

if __name__ == "__main__":
    args = parser(__doc__).parse_args()
    res = sweep(args, METHODS)
    towns = args.towns.split(",")
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.8))
    lines = ["| Method | " + " | ".join(f"{t} APL" for t in towns) + " |", "|---|" + "---|" * len(towns)]
    for j, (m, c) in enumerate(METHODS):
        area = [mean_std([r["metrics"]["area_m2"] for r in group(res, m, c, t)]) for t in towns]
        apl = [mean_std([r["metrics"]["apl_m"] for r in group(res, m, c, t)]) for t in towns]
        x = np.arange(len(towns)) + (j - 0.5) * 0.38
        axes[0].bar(x, [a[0] for a in area], 0.38, yerr=[a[1] for a in area], label=label(m, c))
        axes[1].bar(x, [a[0] for a in apl], 0.38, yerr=[a[1] for a in apl], label=label(m, c))
        lines.append(f"| {label(m, c)} | " + " | ".join(f"{a[0]:.2f} ± {a[1]:.2f}" for a in apl) + " |")
    for ax, name in zip(axes, ("Area (m²)", "APL (m)")):
        ax.set_xticks(range(len(towns)), towns)
        ax.set_ylabel(name)
        ax.legend()
    fig.suptitle(f"Guidance ablation ({args.preset} preset, mean ± std over seeds)")
    fig.tight_layout()
    out = result_file(args, "guidance_ablation", "png")
    fig.savefig(out, dpi=110)
    shrink_png(out)
    write_text(result_file(args, "guidance_ablation", "md"), "\n".join(lines) + "\n")
    print(f"wrote {out}")
