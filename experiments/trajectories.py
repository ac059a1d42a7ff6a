"""Fig. 4: top-down maps of each method's path (red), start (green star), end (blue star), in
towns 1, 3 and 5 (seed 0)."""

import numpy as np

from _common import group, label, parser, result_file, shrink_png, sweep

METHODS = [("nomad", None), ("rnd", None), ("random", None), ("vanderer", None)]

if __name__ == "__main__":
    p = parser(__doc__)
    p.set_defaults(towns="town01,town03,town05", seeds="0")
    p.add_argument("--methods", default=",".join(m for m, _ in METHODS),
                   help="the columns, among " + ", ".join(m for m, _ in METHODS))
    args = p.parse_args()
    unknown = sorted(set(args.methods.split(",")) - {m for m, _ in METHODS})
    if unknown:
        raise SystemExit(f"--methods: unknown {unknown}; choose from {[m for m, _ in METHODS]}")
    METHODS = [(m, c) for m, c in METHODS if m in args.methods.split(",")]
    res = sweep(args, METHODS)
    import cv2

    from vanderer_jax.env import maps, towns as T

    rows = []
    for t in args.towns.split(","):
        town = T.get_town(t)
        tiles = []
        for m, c in METHODS:
            rs = group(res, m, c, t)
            pos = np.array(rs[0]["trace"]["positions"]) if rs else None
            img = maps.draw_map(town, path=pos, start=None if pos is None else pos[0],
                                end=None if pos is None else pos[-1], size_px=360)
            img = np.ascontiguousarray(img)
            cv2.putText(img, f"{label(m, c)} {t}", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
            tiles.append(img)
        rows.append(np.concatenate(tiles, axis=1))
    out = result_file(args, "trajectories", "png")
    maps.save_png(np.concatenate(rows, axis=0), out)
    shrink_png(out)
    print(f"wrote {out}")
