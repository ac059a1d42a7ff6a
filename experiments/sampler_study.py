"""How much of a plan does the initial noise x_T decide, under DDPM and under DDIM?

At junction-approach states (experiments/_junctions.py) of every town, the 4 context frames are
rendered and encoded, c_t comes from the town's shipped policy, and then:

(a) DDPM: an M x M grid (M initial noises x_T times M chain-noise sets, the same M chain sets
    for every x_T) -> final waypoint (robot frame). Its variance (x plus y) is split into the
    share explained by x_T alone (variance over x_T of the mean over chains) and by the chain
    alone (variance over chains of the mean over x_T), each over the total variance.
(b) DDIM: M*M initial noises -> the final waypoint's total variance (x_T is the sampler's only
    input, so its share is 1 by construction; checked numerically: the same x_T twice, and with
    different chain noises passed in, gives the same plan).
(c) both samplers, N candidates (the preset's num_candidates) per state: how many distinct exits
    their world-frame final waypoints reach (`_junctions.classify_exit`), and the share of -1.

Writes <out>_<preset>.json (per state and summary) and <out>_<preset>.md.

    python experiments/sampler_study.py --states-per-town 10 --samples 8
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
    p.add_argument("--samples", type=int, default=8, help="M: the DDPM grid is M x_T x M chains")
    p.add_argument("--candidates", type=int, default=None, help="N (default: the preset's num_candidates)")
    p.add_argument("--out", default=os.path.join(HERE, "results", "sampler_study"))
    return p.parse_args(argv)


def build(cfg, env):
    """One jitted function (both samplers) that takes any town's params: compiles once."""
    import dataclasses

    import jax
    import jax.numpy as jnp

    from vanderer_jax import guidance, policy

    pc_ddim = dataclasses.replace(cfg.policy, sampler="ddim")
    pc_ddpm = dataclasses.replace(cfg.policy, sampler="ddpm")
    K, H = cfg.policy.num_diffusion_steps, cfg.policy.horizon

    def final_wp(pp, pc, c_t, x_T, chain):
        return policy.actions_to_waypoints(policy.denoise_actions(pp, pc, c_t, x_T, chain), pc)

    def study(params, town_index, poses, key, m, n):
        frames = jax.vmap(lambda p: env.render_pose(town_index, p))(poses)  # (4, S, S, 3)
        latents = guidance.encode_frames(params, cfg, frames)
        c_t = policy.encode_context(params.policy, cfg.policy, latents)
        k = jax.random.split(key, 6)
        # (a) DDPM grid, row i = x_T i, column j = chain set j
        x_T = jax.random.normal(k[0], (m, H, 2))
        chains = jax.random.normal(k[1], (m, K, H, 2))
        grid_x = jnp.repeat(x_T, m, axis=0)  # index i * m + j
        grid_c = jnp.moveaxis(jnp.tile(chains, (m, 1, 1, 1)), 0, 1)  # (K, m*m, H, 2)
        ddpm_grid = final_wp(params.policy, pc_ddpm, c_t, grid_x, grid_c)[:, -1].reshape(m, m, 2)
        # (b) DDIM over m*m x_T's, and the determinism checks
        xs = jax.random.normal(k[2], (m * m, H, 2))
        ddim = final_wp(params.policy, pc_ddim, c_t, xs, None)[:, -1]
        ddim_again = final_wp(params.policy, pc_ddim, c_t, xs, None)[:, -1]
        junk = jax.random.normal(k[3], (K, m * m, H, 2))
        ddim_chain = final_wp(params.policy, pc_ddim, c_t, xs, junk)[:, -1]
        # (c) N candidates of each sampler, as a guided step draws them (a chain per candidate)
        cx = jax.random.normal(k[4], (n, H, 2))
        cc = jax.random.normal(k[5], (K, n, H, 2))
        cand_ddpm = final_wp(params.policy, pc_ddpm, c_t, cx, cc)[:, -1]
        cand_ddim = final_wp(params.policy, pc_ddim, c_t, cx, None)[:, -1]
        return dict(ddpm_grid=ddpm_grid, ddim=ddim,
                    ddim_repeat_diff=jnp.max(jnp.abs(ddim - ddim_again)),
                    ddim_chain_diff=jnp.max(jnp.abs(ddim - ddim_chain)),
                    cand_ddpm=cand_ddpm, cand_ddim=cand_ddim)

    return jax.jit(study, static_argnums=(4, 5))


def variance_shares(grid):
    """grid (M_x, M_c, 2) final waypoints -> (share x_T, share chain, total variance m^2)."""
    g = np.asarray(grid, np.float64)
    total = float(g.reshape(-1, 2).var(axis=0).sum())
    by_x = float(g.mean(axis=1).var(axis=0).sum())
    by_c = float(g.mean(axis=0).var(axis=0).sum())
    if total <= 0:
        return float("nan"), float("nan"), total
    return by_x / total, by_c / total, total


def exit_stats(state, pose, ends_robot):
    labels = J.classify_exits(state, J.robot_to_world(pose, ends_robot))
    return {"labels": labels.tolist(), "distinct": int(len(set(labels[labels >= 0].tolist()))),
            "share_minus1": float(np.mean(labels < 0))}


def summarise(rows):
    def stat(key, fn):
        vals = np.array([r[key] for r in rows], np.float64)
        vals = vals[np.isfinite(vals)]
        return float(fn(vals)) if len(vals) else float("nan")

    out = {"states": len(rows)}
    for key in ("ddpm_share_xT", "ddpm_share_chain", "ddpm_total_var", "ddim_total_var"):
        out[key + "_median"] = stat(key, np.median)
        out[key + "_mean"] = stat(key, np.mean)
    for s in ("ddpm", "ddim"):
        d = np.array([r[f"{s}_exits"]["distinct"] for r in rows])
        out[f"{s}_exits_mean"] = float(d.mean())
        out[f"{s}_frac_ge2"] = float(np.mean(d >= 2))
        out[f"{s}_share_minus1"] = float(np.mean([r[f"{s}_exits"]["share_minus1"] for r in rows]))
        g = np.array([r[f"{s}_grid_exits"]["distinct"] for r in rows])
        out[f"{s}_grid_exits_mean"] = float(g.mean())
        out[f"{s}_grid_frac_ge2"] = float(np.mean(g >= 2))
    out["junction_exits_mean"] = float(np.mean([r["n_exits"] for r in rows]))
    return out


def markdown(summary, args, n, info) -> str:
    m = args.samples
    lines = [f"# Sampler study ({args.preset} preset): what decides the plan at a junction approach", "",
             f"States: {info['states']} junction approaches (15-30 m before the node, "
             f"{args.states_per_town} per town, seed {args.seed}); the town's shipped policy. "
             f"(a) DDPM, {m} x_T x {m} chain-noise sets: share of the final waypoint's variance (x + y) "
             f"explained by x_T alone and by the chain alone (the rest is their interaction). "
             f"(b) DDIM, {m * m} x_T's: total variance (x_T's share is 1 by construction; "
             f"max |plan difference| for the same x_T twice: {info['ddim_repeat_diff']:.2g} m, with "
             f"different chain noises passed in: {info['ddim_chain_diff']:.2g} m). "
             f"(c) {n} candidates per state and sampler: distinct exits their end points reach "
             f"(`_junctions.classify_exit`; -1 = still in the junction disc or back the way it came).",
             "",
             "## Variance of the final waypoint", "",
             "| town | states | DDPM share x_T (median / mean) | DDPM share chain (median / mean) "
             "| DDPM total var m^2 (median / mean) | DDIM total var m^2 (median / mean) |",
             "|---|---|---|---|---|---|"]
    for town, s in summary.items():
        lines.append(f"| {town} | {s['states']} | {s['ddpm_share_xT_median']:.3f} / {s['ddpm_share_xT_mean']:.3f} "
                     f"| {s['ddpm_share_chain_median']:.3f} / {s['ddpm_share_chain_mean']:.3f} "
                     f"| {s['ddpm_total_var_median']:.1f} / {s['ddpm_total_var_mean']:.1f} "
                     f"| {s['ddim_total_var_median']:.1f} / {s['ddim_total_var_mean']:.1f} |")
    lines += ["", f"## Exits reached by {n} candidates (and by the {m * m} grid samples)", "",
              "| town | exits at the junction (mean) | DDPM distinct exits (mean) | DDPM states >= 2 exits "
              "| DDPM share -1 | DDIM distinct exits (mean) | DDIM states >= 2 exits | DDIM share -1 "
              f"| DDPM {m * m}: states >= 2 | DDIM {m * m}: states >= 2 |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for town, s in summary.items():
        lines.append(f"| {town} | {s['junction_exits_mean']:.2f} | {s['ddpm_exits_mean']:.2f} "
                     f"| {s['ddpm_frac_ge2']:.2f} | {s['ddpm_share_minus1']:.2f} | {s['ddim_exits_mean']:.2f} "
                     f"| {s['ddim_frac_ge2']:.2f} | {s['ddim_share_minus1']:.2f} "
                     f"| {s['ddpm_grid_frac_ge2']:.2f} | {s['ddim_grid_frac_ge2']:.2f} |")
    lines += ["", f"Wall time {info['seconds']:.0f} s (compile {info['compile_seconds']:.0f} s), one CPU core.", ""]
    return "\n".join(lines)


def main(argv=None):
    args = parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    from tqdm import tqdm

    from vanderer_jax import pretrained
    from vanderer_jax.cli import enable_compilation_cache
    enable_compilation_cache()
    t0 = time.time()
    town_names, base, env, states = J.approach_study(args.towns, args.preset, args.states_per_town, args.seed)
    n = args.candidates or base.guidance.num_candidates
    study = None
    rows, compile_s = [], 0.0
    bar = tqdm(total=sum(len(v) for v in states.values()), desc="sampler study", unit="state")
    for ti, town in enumerate(town_names):
        params, cfg, _ = pretrained.load_params(base, "random", town=town)
        if study is None:
            study = build(cfg, env)
        for si, st in enumerate(states[town]):
            key = jax.random.fold_in(jax.random.fold_in(jax.random.key(args.seed), ti), si)
            t1 = time.time()
            out = jax.device_get(study(params, ti, st.poses, key, args.samples, n))
            if not rows:
                compile_s = time.time() - t1
            a_x, a_c, var_ddpm = variance_shares(out["ddpm_grid"])
            ddim = np.asarray(out["ddim"], np.float64)
            rows.append({
                "town": town, "lane": st.lane, "node": st.node, "dist": st.dist, "pose": st.pose.tolist(),
                "n_exits": len(st.exit_nodes),
                "ddpm_share_xT": a_x, "ddpm_share_chain": a_c, "ddpm_total_var": var_ddpm,
                "ddim_total_var": float(ddim.var(axis=0).sum()),
                "ddim_repeat_diff": float(out["ddim_repeat_diff"]),
                "ddim_chain_diff": float(out["ddim_chain_diff"]),
                "ddpm_exits": exit_stats(st, st.pose, out["cand_ddpm"]),
                "ddim_exits": exit_stats(st, st.pose, out["cand_ddim"]),
                "ddpm_grid_exits": exit_stats(st, st.pose, np.asarray(out["ddpm_grid"]).reshape(-1, 2)),
                "ddim_grid_exits": exit_stats(st, st.pose, ddim),
                "cand_ddpm_end": np.asarray(out["cand_ddpm"]).round(3).tolist(),
                "cand_ddim_end": np.asarray(out["cand_ddim"]).round(3).tolist(),
            })
            bar.update(1)
    bar.close()
    summary = {t: summarise([r for r in rows if r["town"] == t]) for t in town_names}
    summary["pooled"] = summarise(rows)
    info = {"states": len(rows), "seconds": time.time() - t0, "compile_seconds": compile_s,
            "ddim_repeat_diff": max(r["ddim_repeat_diff"] for r in rows),
            "ddim_chain_diff": max(r["ddim_chain_diff"] for r in rows)}
    assert info["ddim_repeat_diff"] < 1e-4 and info["ddim_chain_diff"] < 1e-4, \
        f"DDIM is not a function of x_T alone: {info}"
    J.write_results(f"{args.out}_{args.preset}",
                    {"args": vars(args), "candidates": n, "info": info, "summary": summary, "states": rows},
                    markdown(summary, args, n, info))


if __name__ == "__main__":
    main()
