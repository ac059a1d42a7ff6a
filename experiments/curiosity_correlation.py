"""Do visual and geometric curiosity correlate? (the paper claims so; we measure it)

Along VANDERER runs, at every policy call: the VCM novelty the guided step gave each candidate
plan, and its geometric novelty = distance from the candidate's end point (its last waypoint placed
in the world with the car's true pose when it was proposed) to the nearest position the car had
visited before that call. Three Spearman correlations per town, pooled over seeds:

  executed        one pair per call: the executed plan itself, scored by the same world model and
                  VCM (`score_executed`; under CEM the executed plan is a fresh sample from the
                  refitted distribution, not one of the candidates); calls where guidance was
                  skipped (variance gate) or the database was empty are left out
  all candidates  every (call, candidate) pair, pooled
  within a call   the mean over calls of the rho among that call's N candidates (does the cost
                  rank the candidates of one step as geometry does?)

The raw arrays go to results/curiosity_correlation_<preset>/<town>_s<seed>.npz, so other
statistics need no rerun.

`--from-runs DIR` computes the last two from a sweep's finished VANDERER runs instead (their
`decisions.npz`: candidates' end points and scores, poses; the JSON's positions), with no rerun;
the executed plan's own score is there only if the sweep ran with `score_executed`.

    python experiments/curiosity_correlation.py --calls 100 --seeds 0 --tag _ddim_100
    python experiments/curiosity_correlation.py --from-runs experiments/results/runs_cpu_300_ddim --tag _ddim_300
"""

import os

import jax
import numpy as np

from _common import CALLS, parser, result_file, write_text


def spearman(a, b):
    from scipy.stats import spearmanr

    return float(spearmanr(a, b).statistic)


def geometric_novelty(trace, start_pose, plans=None):
    """Distance of each plan's end point to the nearest position visited before its call:
    plans (calls, N, H, 2) robot frame (default: the candidates) -> (calls, N)."""
    pos = np.asarray(trace.positions)  # (calls, substeps, 2)
    poses = np.concatenate([np.asarray(start_pose)[None], np.asarray(trace.poses)[:-1]], 0)
    cands = np.asarray(trace.candidates if plans is None else plans)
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


def from_runs(args):
    """Pooled and within-call correlations from a sweep folder's VANDERER runs (no rerun)."""
    import glob
    import json
    from types import SimpleNamespace

    lines = [f"Spearman rho of VCM novelty vs geometric novelty, from the finished runs in "
             f"`{os.path.relpath(args.from_runs, os.path.dirname(os.path.abspath(__file__)))}` (pairs in brackets)", "",
             "| town | runs | executed plan | all candidates, pooled | within a call (mean) |", "|---|---|---|---|---|"]
    for town in args.towns.split(","):
        execd, pooled, within, runs = ([], []), ([], []), [], 0
        for f in sorted(glob.glob(os.path.join(args.from_runs, f"vanderer_{town}_s*.json"))):
            dec_path = f[:-len(".json")] + ".decisions.npz"
            if not os.path.exists(dec_path):
                continue
            with open(f) as fh:
                res = json.load(fh)
            d = np.load(dec_path)
            calls = len(d["poses"])
            trace = SimpleNamespace(positions=np.asarray(res["trace"]["positions"]).reshape(calls, -1, 2),
                                    poses=d["poses"])
            start = np.asarray(res["trace"]["start_pose"])
            g = geometric_novelty(trace, start, d["cand_end"].astype(np.float64)[:, :, None])
            n = d["scores"].astype(np.float64)
            ok = np.isfinite(n)
            pooled[0].append(n[ok])
            pooled[1].append(g[ok])
            n_exec = d["executed_score"].astype(np.float64)
            ex = d["guided"] & np.isfinite(n_exec)
            if ex.any():
                g_exec = geometric_novelty(trace, start, d["executed"].astype(np.float64)[:, None])[:, 0]
                execd[0].append(n_exec[ex])
                execd[1].append(g_exec[ex])
            for i in range(calls):
                if ok[i].sum() >= 3 and np.ptp(n[i][ok[i]]) > 0 and np.ptp(g[i][ok[i]]) > 0:
                    within.append(spearman(n[i][ok[i]], g[i][ok[i]]))
            runs += 1
        if not runs:
            continue
        cells = []
        for a, b in (execd, pooled):
            a = np.concatenate(a) if a else np.zeros(0)
            b = np.concatenate(b) if b else np.zeros(0)
            cells.append(f"{spearman(a, b):+.3f} ({len(a)})" if len(a) > 2 else "not scored")
        cells.append(f"{np.mean(within):+.3f} ({len(within)} calls)" if within else "n/a")
        lines.append(f"| {town} | {runs} | " + " | ".join(cells) + " |")
    write_text(result_file(args, "curiosity_correlation", "md"), "\n".join(lines) + "\n")


class Pooled:
    """The three correlations of one town, pooled over its seeds' raw arrays."""

    def __init__(self):
        self.execd, self.pooled, self.within = ([], []), ([], []), []

    def add(self, vcm_novelty, geometric_novelty, guided, executed_vcm_novelty, executed_geometric_novelty, **_):
        n, g = vcm_novelty, geometric_novelty
        ok = np.isfinite(n)  # unscored candidates (a shut variance gate) read -inf
        self.pooled[0].append(n[ok])
        self.pooled[1].append(g[ok])
        ex = guided & np.isfinite(executed_vcm_novelty)
        self.execd[0].append(executed_vcm_novelty[ex])
        self.execd[1].append(executed_geometric_novelty[ex])
        self.within += [spearman(n[i][ok[i]], g[i][ok[i]]) for i in range(len(n))
                        if ok[i].sum() >= 3 and np.ptp(n[i][ok[i]]) > 0 and np.ptp(g[i][ok[i]]) > 0]

    def row(self, town: str) -> str:
        if not self.pooled[0]:
            return f"| {town} | not run | | |"
        cells = []
        for a, b in (self.execd, self.pooled):
            a, b = np.concatenate(a), np.concatenate(b)
            cells.append(f"{spearman(a, b):+.3f} ({len(a)})" if len(a) > 2 else "n/a")
        cells.append(f"{np.mean(self.within):+.3f} ({len(self.within)} calls)" if self.within else "n/a")
        return f"| {town} | " + " | ".join(cells) + " |"


if __name__ == "__main__":
    p = parser(__doc__)
    p.add_argument("--cost", default=None)
    p.add_argument("--from-runs", default=None, metavar="DIR",
                   help="compute from a sweep folder's finished VANDERER runs (no rerun)")
    args = p.parse_args()
    if args.from_runs:
        from_runs(args)
        raise SystemExit(0)
    from vanderer_jax import explore, pretrained
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env
    from tqdm.auto import tqdm

    from vanderer_jax.sweep import seed_keys

    raw_dir = result_file(args, "curiosity_correlation")
    lines = ["Spearman rho of VCM novelty vs geometric novelty (pairs in brackets)", "",
             "| town | executed plan | all candidates, pooled | within a call (mean) |", "|---|---|---|---|"]
    for town in args.towns.split(","):
        seeds = [int(s) for s in args.seeds.split(",")]
        stats = Pooled()
        if args.report_only:  # from the raw arrays of an earlier run; nothing is run
            for seed in seeds:
                path = os.path.join(raw_dir, f"{town}_s{seed}.npz")
                if os.path.exists(path):
                    with np.load(path) as z:
                        stats.add(**{k: z[k] for k in z.files})
            lines.append(stats.row(town))
            continue
        cfg = get_preset(args.preset).replace(guidance={"strategy": "vanderer", "score_executed": True,
                                                        **({"cost": args.cost} if args.cost else {})},
                                              env={"town": town})
        if args.random_init:
            params = pretrained.random_params(cfg, jax.random.key(0), cfg.guidance.strategy)
        else:
            params, cfg, _ = pretrained.load_params(cfg, "vanderer", town=town, weights_dir=args.weights)
        env = make_env(town, cfg.env)
        # one jitted function per town (built outside the seed loop, so it compiles once)
        fn = jax.jit(lambda prm, a, b: explore.run_episode(prm, cfg, env, b, args.calls or CALLS[town], reset_key=a))
        for seed in tqdm(seeds, desc=f"curiosity_correlation {town}", unit="seed"):
            rk, pk = seed_keys(seed)
            _, _, trace = fn(params, rk, pk)
            raw = dict(vcm_novelty=np.asarray(trace.novelty),
                       geometric_novelty=geometric_novelty(trace, trace.start_pose),  # (calls, N)
                       chosen=np.asarray(trace.chosen), guided=np.asarray(trace.guided),
                       executed_vcm_novelty=np.asarray(trace.executed_novelty),  # (calls,)
                       executed_geometric_novelty=geometric_novelty(
                           trace, trace.start_pose, np.asarray(trace.waypoints)[:, None])[:, 0])
            os.makedirs(raw_dir, exist_ok=True)
            np.savez(os.path.join(raw_dir, f"{town}_s{seed}.npz"), **raw)
            stats.add(**raw)
        lines.append(stats.row(town))
    write_text(result_file(args, "curiosity_correlation", "md"), "\n".join(lines) + "\n")
