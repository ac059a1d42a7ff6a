"""What does CEM's refit, by itself, do to the plan VANDERER executes?

VANDERER keeps one Gaussian over the policy's initial noise x_T across calls (reset every P),
refits it to the top-r of N candidates L times per call, and executes a fresh draw from it
(the paper's Sec. III-C). Under DDIM x_T alone decides the plan, so the plan executed is the
policy's map of a draw from the refit distribution, which after a few refits is not the policy's
prior N(0, I): the elites' mean and spread shrink the draw's norm.

This isolates that effect from the score: at junction-approach states (experiments/_junctions.py)
the candidates are scored by an uninformative score (independent normal draws, what a score
that does not rank plans by geometry amounts to), the CEM state is advanced for k calls of L
refits each, and then the executed noise is drawn as VANDERER draws it. Against plans from the
prior, per k:

- |x_T| / sqrt(dim) (1 for the prior, in expectation);
- the share of plans whose waypoints put the car's footprint on a collidable box
  (`towns.car_collides`, margin 0: the plan itself drives into the curb or a building);
- the share whose end is still in the junction disc or points back (`_junctions.classify_exit`
  = -1), and the exits reached.

    python experiments/refit_noise.py --towns town01,town02,town03,town04,town05 --states-per-town 10
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))


def parse_args(argv=None):
    p = J.study_parser(__doc__.split("\n")[0], states_per_town=10)
    p.add_argument("--histories", type=int, default=64,
                   help="independent CEM histories per state and k (one executed draw each)")
    p.add_argument("--calls", default="0,1,2,4,9",
                   help="k: calls of L refits before the executed draw (0 = the prior; P - 1 is the "
                        "most a distribution is refit before its reset)")
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    p.add_argument("--tag", default="")
    p.add_argument("--out", default=os.path.join(HERE, "results", "refit_noise"))
    return p.parse_args(argv)


def refit_history(key, g, dim: int, calls: int, score_fn=None):
    """One CEM history as VANDERER runs it (N candidates, L refits of the top r per call, std
    floored at min_std; `g` a GuidanceConfig), its candidates scored by `score_fn(flat (N, dim),
    key) -> (N,)` (default: independent normal draws, a score that ranks nothing). Returns
    (calls + 1, dim): row 0 a draw from the prior, row k the executed noise drawn after k calls."""
    import jax
    import jax.numpy as jnp

    from vanderer_jax import cem

    if score_fn is None:
        score_fn = lambda flat, k: jax.random.normal(k, (flat.shape[0],))  # noqa: E731

    def call(state, k):
        def refit(st, kk):
            k_s, k_v = jax.random.split(kk)
            flat = cem.sample(st, k_s, g.num_candidates)
            return cem.update(st, flat, score_fn(flat, k_v), g.top_r, g.min_std), None
        k_it, k_x = jax.random.split(k)
        state, _ = jax.lax.scan(refit, state, jax.random.split(k_it, g.cem_iters))
        return state, cem.sample(state, k_x, 1)[0]

    k0, k1 = jax.random.split(key)
    prior = cem.sample(cem.init(dim), k0, 1)[0]
    _, after = jax.lax.scan(call, cem.init(dim), jax.random.split(k1, max(calls, 1)))
    return jnp.concatenate([prior[None], after[:calls]], axis=0)


def build(cfg, env, ks):
    """One jitted function: the executed noises after each k of `ks` refit calls -> plans."""
    import jax
    import jax.numpy as jnp

    from vanderer_jax import guidance, policy

    H = cfg.policy.horizon
    dim = H * 2
    kmax = max(ks)

    def study(params, town_index, poses, key, n_hist):
        frames = jax.vmap(lambda p: env.render_pose(town_index, p))(poses)
        latents = guidance.encode_frames(params, cfg, frames)
        c_t = policy.encode_context(params.policy, cfg.policy, latents)
        noises = jax.vmap(lambda k: refit_history(k, cfg.guidance, dim, kmax))(jax.random.split(key, n_hist))
        noises = noises[:, jnp.asarray(ks)]  # (n_hist, len(ks), dim)
        x_T = noises.reshape(-1, H, 2)
        wp = policy.actions_to_waypoints(policy.denoise_actions(params.policy, cfg.policy, c_t, x_T, None),
                                         cfg.policy)
        return {"norm": jnp.linalg.norm(noises, axis=-1) / jnp.sqrt(dim),
                "waypoints": wp.reshape(n_hist, len(ks), H, 2)}

    return jax.jit(study, static_argnums=(4,))


def plan_hits_box(town, pose, wp_robot) -> bool:
    """Does the car, placed at the plan's waypoints (heading along the plan), overlap a box?"""
    from vanderer_jax.env import towns

    pts = np.concatenate([np.zeros((1, 2)), np.asarray(wp_robot, np.float64)], axis=0)
    world = J.robot_to_world(pose, pts)
    d = np.diff(world, axis=0)
    for (x, y), (dx, dy) in zip(world[1:], d):
        if np.hypot(dx, dy) < 1e-3:
            continue
        if towns.car_collides(town, float(x), float(y), float(np.arctan2(dy, dx)), margin=0.0):
            return True
    return False


def summarise(rows, ks):
    out = {}
    for j, k in enumerate(ks):
        norm = np.concatenate([r["norm"][:, j] for r in rows])
        hit = np.concatenate([r["hit"][:, j] for r in rows])
        minus1 = np.concatenate([r["labels"][:, j] < 0 for r in rows])
        distinct = [len(set(r["labels"][:, j][r["labels"][:, j] >= 0].tolist())) for r in rows]
        out[str(k)] = {"norm_median": float(np.median(norm)), "norm_p10": float(np.quantile(norm, 0.1)),
                       "hit_box": float(hit.mean()), "hit_box_se": float(hit.std() / np.sqrt(max(len(rows), 1))),
                       "share_minus1": float(minus1.mean()), "distinct_exits_mean": float(np.mean(distinct)),
                       "states_with_any_hit": float(np.mean([r["hit"][:, j].any() for r in rows]))}
    return out


def markdown(summary, args, ks, cfg, info) -> str:
    g = cfg.guidance
    lines = [f"# CEM's refit under an uninformative score ({args.preset} preset)", "",
             f"{info['states']} junction approaches (15-30 m before a node with >= 2 exits, "
             f"{args.states_per_town} per town, seed {args.seed}); weights {args.weights or 'shipped'}. "
             f"Per state {args.histories} CEM histories (N = {g.num_candidates}, r = {g.top_r}, "
             f"L = {g.cem_iters}, min std {g.min_std}) with scores drawn independently of the plans; "
             f"after k calls the executed noise is drawn from the refit Gaussian, as VANDERER draws it, "
             f"and planned by DDIM (k = 0: the policy's prior N(0, I), what NoMaD* executes). "
             "`hit box`: the car placed at the plan's waypoints overlaps a collidable box (margin 0). "
             "`-1`: the end is still in the junction disc or points back.", ""]
    for town, s in summary.items():
        lines += [f"## {town}", "",
                  "| k (refit calls) | median |x_T| / sqrt(dim) (10th pct) | plans into a box | states with any "
                  "| end -1 | distinct exits (of the state's draws) |",
                  "|---|---|---|---|---|---|"]
        for k in ks:
            r = s[str(k)]
            lines.append(f"| {k} | {r['norm_median']:.2f} ({r['norm_p10']:.2f}) | {r['hit_box']:.3f} "
                         f"| {r['states_with_any_hit']:.2f} | {r['share_minus1']:.3f} | {r['distinct_exits_mean']:.2f} |")
        lines.append("")
    lines.append(f"Wall time {info['seconds']:.0f} s (compile {info['compile_seconds']:.0f} s), one CPU core.")
    return "\n".join(lines) + "\n"


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from tqdm import tqdm

    from vanderer_jax import pretrained
    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.env import towns

    ks = sorted({int(k) for k in args.calls.split(",") if k.strip()})
    if not ks or ks[0] < 0:
        raise SystemExit(f"--calls must be integers >= 0, got {args.calls!r}")
    if args.histories < 1 or args.states_per_town < 1:
        raise SystemExit("--histories and --states-per-town must be >= 1")
    enable_compilation_cache()
    t0 = time.time()
    town_names, base, env, states = J.approach_study(args.towns, args.preset, args.states_per_town, args.seed)
    study, cfg, compile_s, rows = None, base, 0.0, []
    bar = tqdm(total=sum(len(v) for v in states.values()), desc="refit noise", unit="state")
    for ti, town in enumerate(town_names):
        params, cfg, _ = pretrained.load_params(base, "vanderer", town=town, weights_dir=args.weights)
        if study is None:
            study = build(cfg, env, ks)
        tw = towns.get_town(town)
        for si, st in enumerate(states[town]):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), ti), si)
            t1 = time.time()
            out = jax.device_get(study(params, ti, st.poses, key, args.histories))
            if not rows:
                compile_s = time.time() - t1
            wp = np.asarray(out["waypoints"], np.float64)  # (hist, len(ks), H, 2)
            hit = np.array([[plan_hits_box(tw, st.pose, wp[h, j]) for j in range(len(ks))]
                            for h in range(wp.shape[0])])
            labels = np.stack([J.classify_exits(st, J.robot_to_world(st.pose, wp[:, j, -1]))
                               for j in range(len(ks))], axis=1)
            rows.append({"town": town, "lane": st.lane, "node": st.node, "norm": np.asarray(out["norm"]),
                         "hit": hit, "labels": labels})
            bar.update(1)
    bar.close()
    summary = {t: summarise([r for r in rows if r["town"] == t], ks) for t in town_names}
    summary["pooled"] = summarise(rows, ks)
    info = {"states": len(rows), "seconds": time.time() - t0, "compile_seconds": compile_s}
    J.write_results(f"{args.out}_{args.preset}{args.tag}",
                    {"args": vars(args), "calls": ks, "info": info, "summary": summary,
                     "states": [{"town": r["town"], "lane": r["lane"], "node": r["node"],
                                 "hit_box": r["hit"].mean(axis=0).tolist(),
                                 "minus1": (r["labels"] < 0).mean(axis=0).tolist()} for r in rows]},
                    markdown(summary, args, ks, cfg, info))


if __name__ == "__main__":
    main()
