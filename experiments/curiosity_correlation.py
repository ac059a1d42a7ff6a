"""Do visual and geometric curiosity correlate? (the paper claims so; we measure it)

Along VANDERER runs, for every policy call and every candidate plan: the VCM novelty the guided
step gave it, and its geometric novelty = distance from the candidate's end point (its last
waypoint placed in the world at the car's pose when it was proposed) to the nearest position the
car had visited before that call. Spearman rho per town, pooled over seeds and calls; calls whose
database was empty (+inf novelty) are left out.
"""

import os

import jax
import numpy as np

from _common import CALLS, HERE, parser, write_text


def spearman(a, b):
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def geometric_novelty(trace, start_pose):
    pos = np.asarray(trace.positions)  # (calls, substeps, 2)
    poses = np.concatenate([np.asarray(start_pose)[None], np.asarray(trace.poses)[:-1]], 0)
    cands = np.asarray(trace.candidates)  # (calls, N, H, 2) robot frame at the call
    vis, g = [np.asarray(start_pose)[None, :2]], []
    for i in range(len(poses)):
        x, y, yaw = poses[i]
        c, s = np.cos(yaw), np.sin(yaw)
        end = cands[i, :, -1]
        world = np.stack([x + c * end[:, 0] - s * end[:, 1], y + s * end[:, 0] + c * end[:, 1]], -1)
        visited = np.concatenate(vis, 0)
        d = np.sqrt(((world[:, None] - visited[None]) ** 2).sum(-1)).min(1)
        g.append(d)
        vis.append(pos[i])
    return np.stack(g)


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--cost", default=None)
    args = p.parse_args()
    from vanderer_jax import explore, pretrained
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env
    from tqdm.auto import tqdm

    from vanderer_jax.sweep import seed_keys

    lines = ["| town | Spearman rho (VCM novelty vs geometric novelty) | pairs |", "|---|---|---|"]
    for town in args.towns.split(","):
        cfg = get_preset(args.preset).replace(guidance={"strategy": "vanderer", **({"cost": args.cost} if args.cost else {})},
                                              env={"town": town})
        if args.random_init:
            params = pretrained.random_params(cfg, jax.random.key(0), cfg.guidance.strategy)
        else:
            params, cfg, _ = pretrained.load_params(cfg, "vanderer", town=town, weights_dir=args.weights)
        env = make_env(town, cfg.env)
        vcm, geo = [], []
        # one jitted function per town (built outside the seed loop, so it compiles once)
        fn = jax.jit(lambda prm, a, b: explore.run_episode(prm, cfg, env, b, args.calls or CALLS[town], reset_key=a))
        for seed in tqdm([int(s) for s in args.seeds.split(",")], desc=f"curiosity_correlation {town}", unit="seed"):
            rk, pk = seed_keys(seed)
            _, _, trace = fn(params, rk, pk)
            g = geometric_novelty(trace, trace.start_pose)
            n = np.asarray(trace.novelty)
            ok = np.isfinite(n)
            vcm.append(n[ok])
            geo.append(g[ok])
        vcm, geo = np.concatenate(vcm), np.concatenate(geo)
        rho = spearman(vcm, geo) if len(vcm) > 2 else float("nan")
        lines.append(f"| {town} | {rho:+.3f} | {len(vcm)} |")
    write_text(os.path.join(HERE, "results", f"curiosity_correlation_{args.preset}.md"), "\n".join(lines) + "\n")
