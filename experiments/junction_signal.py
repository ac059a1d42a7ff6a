"""Where is the curiosity signal lost at a junction? The cost on true views at several depths.

On the junction benchmark's trials (`junction_bench.py`: the memory sees one exit road, then the
approach), after the decision call, the VCM scores the *true* views rendered along each exit lane
(heading along the lane) at several distances past the junction node, against the memory the
guided step built. Reported per depth: how often the visited exit's view is the least novel of
the exits' views (chance = 1 / exits) and the AUC of (other exit's view more novel than the
visited one's). Compare with the junction benchmark's `oracle_wm` row (views at the candidates'
planned end poses) and VANDERER's (the world model's predictions of them).

    python experiments/junction_signal.py --trials 40 --depths 12,20,28,36
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402
import junction_bench as JB  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--trials", type=int, default=40)
    p.add_argument("--depths", default="12,20,28,36", help="metres past the junction node")
    p.add_argument("--cost", default=None, help="COST or COST+DESCRIPTOR (default: the preset's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(JB.HERE, "results", "junction_signal_cpu"))
    args = p.parse_args(argv)
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    import jax
    import jax.numpy as jnp
    from tqdm import tqdm

    from vanderer_jax import guidance
    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.config import get_preset, parse_cost_spec
    from vanderer_jax.env import make_env

    enable_compilation_cache()
    bargs = JB.parse_args(["--trials", str(args.trials), "--seed", str(args.seed)])
    base = get_preset(args.preset)
    if args.cost:
        base = base.replace(guidance=parse_cost_spec(args.cost))
    town_names = list(JB.TOWNS)
    env = make_env(tuple(town_names), base.env)
    runner = JB.Runner("vanderer", base, env, town_names)
    runner.args = bargs
    depths = [float(d) for d in args.depths.split(",")]
    render = jax.jit(jax.vmap(env.render_pose, in_axes=(None, 0)))
    from vanderer_jax.env import towns

    rows = []
    for tr in tqdm(JB.make_trials(bargs), desc="junction_signal", unit="trial"):
        st = tr["state"]
        _, info, _, memory = runner.drive(tr, bargs.seed)
        params, cfg = runner.params[tr["town"]], runner.cfg
        ti = town_names.index(tr["town"])
        score = lambda poses: np.asarray(guidance.score_novelty(  # noqa: E731
            cfg, guidance.encode_frames(params, cfg, render(ti, jnp.asarray(poses, jnp.float32))), memory))
        poses = np.stack([J.exit_lane_poses(st, e, n=1, start=max(d - st.node_radius, 0.0))[0]
                          for e in range(len(st.exit_nodes)) for d in depths])
        nov = score(poses)
        # the decision call's candidates: their end views as oracle_wm takes them (heading of the
        # last plan segment), with the heading of the chord car -> end point, and snapped to the
        # nearest lane centre point with the lane's heading (privileged)
        cands = np.asarray(info.candidates)
        labels = J.classify_exits(st, J.robot_to_world(st.pose, cands[:, -1]))
        ends = np.asarray(guidance.end_poses(jnp.asarray(st.pose), jnp.asarray(cands)))
        chord = ends.copy()
        chord[:, 2] = np.arctan2(ends[:, 1] - st.pose[1], ends[:, 0] - st.pose[0])
        town = towns.get_town(tr["town"])
        lane_pts = np.concatenate([town.lane_polylines[l] for e in st.exit_lanes for l in e])
        lane_dir = np.concatenate([np.gradient(town.lane_polylines[l], axis=0) for e in st.exit_lanes for l in e])
        near = np.argmin(((ends[:, None, :2] - lane_pts[None]) ** 2).sum(-1), axis=1)
        snapped = np.concatenate([lane_pts[near], np.arctan2(lane_dir[near, 1], lane_dir[near, 0])[:, None]], 1)
        cand = {name: score(p).tolist() for name, p in (("plan", ends), ("chord", chord), ("lane", snapped))}
        rows.append({"id": tr["id"], "visited": tr["visited"], "cand_labels": labels.tolist(),
                     "cand_novelty": cand, "cand_end_offset_m": np.linalg.norm(ends[:, :2] - lane_pts[near], axis=1).tolist(),
                     "cand_heading_err_deg": np.degrees(np.abs(np.angle(np.exp(1j * (ends[:, 2] - snapped[:, 2]))))).tolist(),
                     "novelty": nov.reshape(len(st.exit_nodes), len(depths)).tolist()})
    lines = [f"# Cost on true exit views ({args.preset} preset, cost {args.cost or 'default'})", "",
             f"{len(rows)} junction-benchmark trials; after the decision call the VCM scores the true view "
             "along each exit lane at each distance past the junction node, against the guided step's memory.",
             "", "| depth past node (m) | visited exit's view least novel | chance | AUC other > visited |",
             "|---|---|---|---|"]
    summary = {}
    for j, d in enumerate(depths):
        least, chance, auc = [], [], []
        for r in rows:
            n = np.asarray(r["novelty"])[:, j]
            v = r["visited"]
            least.append(int(np.argmin(n)) == v)
            chance.append(1.0 / len(n))
            others = np.delete(n, v)
            auc.append(np.mean((others > n[v]) + 0.5 * (others == n[v])))
        summary[d] = {"least": float(np.mean(least)), "chance": float(np.mean(chance)), "auc": float(np.mean(auc))}
        lines.append(f"| {d:g} | {np.mean(least):.2f} | {np.mean(chance):.2f} | {np.mean(auc):.2f} |")
    lines += ["", "The decision call's candidates, scored on true views at their end points (trials with "
              "candidates in both the visited and another exit; AUC other > visited):", "",
              "| end view | trials | AUC |", "|---|---|---|"]
    for name in ("plan", "chord", "lane"):
        aucs = []
        for r in rows:
            lab, n = np.asarray(r["cand_labels"]), np.asarray(r["cand_novelty"][name])
            oth, vis = n[(lab >= 0) & (lab != r["visited"])], n[lab == r["visited"]]
            if len(oth) and len(vis):
                aucs.append(np.mean((oth[:, None] > vis[None]) + 0.5 * (oth[:, None] == vis[None])))
        summary[f"candidates_{name}"] = {"trials": len(aucs), "auc": float(np.mean(aucs)) if aucs else None}
        lines.append(f"| {name} | {len(aucs)} | {np.mean(aucs):.2f} |" if aucs else f"| {name} | 0 | - |")
    off = np.concatenate([r["cand_end_offset_m"] for r in rows])
    herr = np.concatenate([r["cand_heading_err_deg"] for r in rows])
    lines += ["", f"Candidates' end points: median {np.median(off):.1f} m from the nearest exit-lane centre, "
              f"heading (last segment) median {np.median(herr):.0f} deg off the lane's (90th percentile "
              f"{np.percentile(herr, 90):.0f} deg)."]
    text = "\n".join(lines) + "\n"
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out + ".md", "w") as f:
        f.write(text)
    with open(args.out + ".json", "w") as f:
        json.dump({"args": vars(args), "summary": summary, "rows": rows}, f)
    print(text)


if __name__ == "__main__":
    main()
