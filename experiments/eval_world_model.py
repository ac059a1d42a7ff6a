"""Evidence for "The navigation world model": prediction error, pictures, and novelty ranking.

On held-out expert drives of every town (collected with `data/expert.py` from held-out start
poses, or the held-out split of --data):

(a) Error of the predicted latent against the real one at time offsets 1, 4 and 8 policy calls
    (`world_model.predict` from the 4 real context latents and the expert's (dx, dy, chord yaw)
    action to the target pose): MSE and the paper's patch distance (`matching.patch_distance`),
    plus the default cost's distance, against two baselines: copying the last context latent, and
    the data set's mean latent.
(b) Decoded predictions beside the real future frames (docs/img/wm_predictions.png).
(c) Ranking preservation: at held-out states, candidate plans sampled from the policy; novelty
    (every cost; the default first) of each candidate's predicted final latent
    (`guidance.imagine_final_latents`, the guided step's own rollout) and of the latent actually
    rendered at the candidate's end pose (`VandererEnv.render_pose`), both against a database of
    the drive's earlier frames (one every `db_stride` calls, as the guided step keeps it).
    Spearman rho between the two over the candidates, per state; and how often the candidate the
    world model scores most novel is among the real top quarter.

    python experiments/eval_world_model.py --preset cpu                    # shipped weights
    python experiments/eval_world_model.py --preset cpu --weights DIR --data DATA_DIR
    python experiments/eval_world_model.py --preset tiny --random-init --towns town02 \
        --drives-per-town 1 --drive-calls 24                               # smoke test

Outputs: experiments/results/eval_world_model/eval_world_model_<preset>.md and .json (--out-dir),
wm_predictions.png (--img-dir, default docs/img).
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
if HERE not in sys.path:
    sys.path.insert(0, HERE)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import curiosity_cost_study as ccs  # noqa: E402
import eval_policy as ep  # noqa: E402
from vanderer_jax import matching  # noqa: E402
from vanderer_jax.config import COSTS, Preset, cost_spec  # noqa: E402

BASELINES = ("world_model", "copy_last", "mean_latent")


# ============================================================================ (a) prediction error
@functools.lru_cache(maxsize=None)
def _pair_metric_fn(top_k: int, spec: str, stride: int):
    """Per-pair distance of a cost spec COST[+DESCRIPTOR] (config.parse_cost_spec)."""
    cost, desc = ccs.split_spec(spec)
    f = matching.pair_cost_fn(cost)
    d = functools.partial(matching.descriptors_for_cost, cost=cost, descriptor=desc)
    return jax.jit(jax.vmap(lambda a, b: f(d(a), d(b), top_k, stride)))


def latent_errors(pred, real, cfg: Preset, costs=("paper",)) -> dict:
    """Per-pair errors of (n, h, w, c) predictions vs real latents: {"mse": (n,), cost: (n,)}."""
    pred = jnp.asarray(pred, jnp.float32)
    real = jnp.asarray(real, jnp.float32)
    h, w, _ = real.shape[1:]
    out = {"mse": np.asarray(jnp.mean((pred - real) ** 2, axis=(1, 2, 3)))}
    for c in costs:
        out[c] = np.asarray(_pair_metric_fn(cfg.guidance.top_k(h * w), c, cfg.guidance.match_stride)(pred, real))
    return out


def wm_actions(poses, idx, offset: int) -> np.ndarray:
    """(n, 3) world-model actions (dx, dy, chord yaw) from frame i to frame i + offset."""
    from vanderer_jax.data import dataset as ds

    p = jnp.asarray(poses)
    i = jnp.asarray(idx)
    return np.asarray(ds.wm_action(p[i], p[i + offset], "chord"))


# ============================================================================ (b) figure
def prediction_figure(rows, offsets, path: str, title: str = "") -> str:
    """rows: list of (label, current frame, [(real frame, decoded prediction) per offset])."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = 1 + 2 * len(offsets)
    fig, axes = plt.subplots(max(len(rows), 1), ncol, figsize=(1.6 * ncol, 1.8 * max(len(rows), 1)), squeeze=False)
    for r, (label, cur, pairs) in enumerate(rows):
        imgs = [(cur, "current")]
        for k, (real, pred) in zip(offsets, pairs):
            imgs += [(real, f"real +{k}"), (pred, f"predicted +{k}")]
        for c, (img, name) in enumerate(imgs):
            ax = axes[r][c]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(name, fontsize=7)
            if c == 0:
                ax.set_ylabel(label, fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ============================================================================ (c) ranking
@functools.lru_cache(maxsize=None)
def _imagine_fn(cfg: Preset):
    from vanderer_jax import guidance

    def f(wm_params, ctx, waypoints, key):
        params = guidance.GuidanceParams(vae=None, world_model=wm_params)
        return guidance.imagine_final_latents(params, cfg, ctx, waypoints, key)

    return jax.jit(f)


def drive_database(latents, step, i: int, db_stride: int, capacity: int):
    """Database of the drive's frames up to frame i (one every db_stride calls counted back from i,
    as the guided step inserts them), the most recent `capacity`, padded: (db (capacity, ...), valid)."""
    start = i - int(step[i])  # first frame of the drive (frames sorted by drive, step)
    sel = np.arange(i, start - 1, -db_stride)[::-1][-capacity:]
    db = np.zeros((capacity,) + latents.shape[1:], np.float32)
    valid = np.zeros((capacity,), bool)
    db[: sel.size] = latents[sel]
    valid[: sel.size] = True
    return db, valid


def top_quarter_hit(pred_nov, real_nov) -> float:
    """Is the candidate with the highest predicted novelty among the real top quarter? (1/0, NaN if
    scores are non-finite or constant)."""
    p, r = np.asarray(pred_nov, np.float64), np.asarray(real_nov, np.float64)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r))) or np.ptp(r) == 0:
        return float("nan")
    q = max(1, int(np.ceil(0.25 * r.size)))
    return float(int(np.argmax(p)) in set(np.argsort(-r, kind="stable")[:q].tolist()))


# ============================================================================ report
def markdown(res: dict) -> str:
    f = ccs._f
    st = res["settings"]
    lines = [f"# The navigation world model ({res['preset']} preset)", "",
             f"Held-out data: {res['data']}. Weights: {res['weights']}. Device: {res['device']}. "
             f"{res['date']}, commit {res['git_commit'][:10]}. World model: {st['sample_steps']} DDIM steps per "
             f"prediction, rollout stride {st['rollout_stride']}.", "",
             "## (a) Predicted vs real latent", "",
             f"Mean over held-out windows (pooled over towns). patch distance = `matching.patch_distance` "
             f"(the paper's cost, top_k = {st['top_k']}); `{res['default_cost']}` = the default cost's distance. "
             "Lower is better.", "",
             "| offset (calls) | windows | WM MSE | copy-last MSE | mean-latent MSE | WM patch dist | copy-last patch dist "
             f"| mean-latent patch dist | WM {res['default_cost']} | copy-last {res['default_cost']} "
             f"| mean-latent {res['default_cost']} |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    dc = res["default_cost"]
    for k, v in res["prediction"]["pooled"].items():
        lines.append(f"| {k} | {v['world_model']['mse']['n']} | " + " | ".join(
            f(v[b][m]["mean"], 3) for m in ("mse", "paper", dc) for b in BASELINES) + " |")
    lines += ["", "Per town, WM / copy-last MSE:", "", "| town | " + " | ".join(f"+{k}" for k in st["offsets"]) + " |",
              "|---|" + "---|" * len(st["offsets"])]
    for t, per in res["prediction"]["per_town"].items():
        lines.append(f"| {t} | " + " | ".join(
            f"{f(per[str(k)]['world_model']['mse']['mean'], 3)} / {f(per[str(k)]['copy_last']['mse']['mean'], 3)}"
            if str(k) in per else "n/a" for k in st["offsets"]) + " |")
    lines += ["", f"(b) Decoded predictions beside the real frames: `{res['paths'].get('figure', '')}`", "",
              "## (c) Does the world model preserve the novelty ranking of candidate plans?", "",
              f"{st['rank_candidates']} policy candidates per state, {res['ranking']['states']} held-out states; "
              f"novelty of the predicted final latent vs of the latent rendered at the candidate's end pose, "
              f"against the drive's earlier frames (every {st['db_stride']} calls). Spearman rho per state over "
              "candidates; top-1 in top-25% = how often the world model's most novel candidate is among the real "
              "top quarter (chance 0.25).", "",
              "| cost | states with finite rho | rho mean | rho median | top-1 in top-25% |", "|---|---|---|---|---|"]
    for c in res["ranking"]["costs"]:
        v = res["ranking"]["pooled"][c]
        lines.append(f"| `{c}`{' (default)' if c == dc else ''}{' (literal)' if c == 'paper' else ''} | "
                     f"{v['rho']['n']} | {f(v['rho']['mean'])} | {f(v['rho']['median'])} | {f(v['top1_hit']['mean'])} |")
    if res["weights"] == "random-init":
        lines += ["", "*Random-init nets: a smoke test of the pipeline, not a result.*"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    ccs.add_common_args(p)
    ep.add_data_args(p)
    p.add_argument("--offsets", default="1,4,8", help="time offsets (policy calls) of the predictions")
    p.add_argument("--grid-examples", type=int, default=4, help="rows of the prediction figure")
    p.add_argument("--rank-states", type=int, default=6, help="held-out states per town for (c)")
    p.add_argument("--rank-candidates", type=int, default=None,
                   help="policy candidates per state (default GuidanceConfig.num_candidates of the preset)")
    p.add_argument("--min-db-calls", type=int, default=8, help="(c): states at least this far into their drive")
    p.add_argument("--mean-frames", type=int, default=2000, help="frames for the mean-latent baseline")
    p.add_argument("--wm-sample-steps", type=int, default=None,
                   help="override WorldModelConfig.sample_steps (DDIM steps per prediction) after loading")
    # the committed results live in their own folder (README links it)
    p.set_defaults(out_dir=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "eval_world_model"))
    args = p.parse_args(argv)
    from tqdm.auto import tqdm

    from vanderer_jax import guidance, policy
    from vanderer_jax.data import dataset as ds
    from vanderer_jax.nets import vae as vae_net

    towns_list = ccs.parse_towns(args.towns)
    cfg = ccs.build_config(args.preset, args.image_size)
    offsets = sorted({int(k) for k in args.offsets.split(",") if k.strip()})
    bad = [k for k in offsets if not 1 <= k <= cfg.world_model.max_offset]
    if bad:
        raise ValueError(f"--offsets {bad} outside 1..{cfg.world_model.max_offset} (WorldModelConfig.max_offset)")
    nets, cfg, winfo = ccs.load_nets(cfg, ["vae", "world_model"], weights_dir=args.weights,
                                     random_init=args.random_init, seed=args.seed)
    cfg = ccs.with_sample_steps(cfg, args.wm_sample_steps)
    weights = dict(winfo)
    data, src = ep.heldout_data(cfg, towns_list, args.data, args.split, args.drives_per_town, args.drive_calls,
                                progress=not args.quiet, max_drives=args.drives_per_town, save_to=args.save_data,
                                arc_tangent_scale=args.arc_tangent_scale)
    present = ep.town_names_present(data)
    key = jax.random.key(args.seed)
    F = cfg.world_model.context_frames
    kmax = max(offsets)
    dc = cost_spec(cfg.guidance)
    rank_costs = tuple(dict.fromkeys((*COSTS, dc)))
    err_costs = tuple(dict.fromkeys(("paper", dc)))
    lat_all = ccs.encode(nets["vae"], cfg, data.frames)
    # the data set's mean latent: of the training split when --data has one, else of the held-out frames
    mean_src = "held-out frames"
    mean_lat = lat_all.mean(0) if len(lat_all) else None
    if args.data is not None and args.split == "val":
        try:
            tr = ds.load_expert_data(args.data, towns=present, split="train")
            if len(tr):
                sel = ep.even_subsample(np.arange(len(tr)), args.mean_frames)
                mean_lat = ccs.encode(nets["vae"], cfg, tr.frames[sel]).mean(0)
                mean_src = f"{len(sel)} training frames"
        except (ValueError, FileNotFoundError):
            pass

    # ---------------------------------------------------------------- (a) + (b)
    per_town, pooled_raw, fig_rows = {}, {}, []
    decode = jax.jit(lambda p_, z: vae_net.vae_decode(p_, cfg.vae, z))
    n_fig = max(1, int(np.ceil(args.grid_examples / max(len(present), 1))))
    for t in tqdm(present, desc="(a) prediction error", disable=args.quiet):
        sel = np.flatnonzero(data.town_mask(t))
        sub = data.select(sel)
        lat = lat_all[sel]
        widx = ep.even_subsample(ds.window_index(sub.drive, sub.step, F, kmax), args.max_windows)
        if widx.size == 0:
            continue
        ctx = lat[widx[:, None] + np.arange(-(F - 1), 1)]
        per_town[t] = {}
        fig_pick = ep.even_subsample(np.arange(widx.size), n_fig)
        preds_fig = {}
        for k in offsets:
            act = wm_actions(sub.poses, widx, k)
            pred = ccs.predict_latents(nets["world_model"], cfg, ctx, act, np.full((widx.size,), k),
                                       jax.random.fold_in(key, 1000 * k + len(per_town)))
            real = lat[widx + k]
            errs = {"world_model": latent_errors(pred, real, cfg, err_costs),
                    "copy_last": latent_errors(ctx[:, -1], real, cfg, err_costs),
                    "mean_latent": latent_errors(np.broadcast_to(mean_lat, real.shape), real, cfg, err_costs)}
            per_town[t][str(k)] = {b: {m: ep._stats(v) for m, v in e.items()} for b, e in errs.items()}
            for b, e in errs.items():
                for m, v in e.items():
                    pooled_raw.setdefault(str(k), {}).setdefault(b, {}).setdefault(m, []).append(v)
            preds_fig[k] = np.asarray(decode(nets["vae"], jnp.asarray(pred[fig_pick])))
        for j, w in enumerate(fig_pick):
            pairs = [(sub.frames[widx[w] + k], (preds_fig[k][j] * 255 + 0.5).astype(np.uint8)) for k in offsets]
            fig_rows.append((f"{t} step {int(sub.step[widx[w]])}", sub.frames[widx[w]], pairs))
    pooled = {k: {b: {m: ep._stats(np.concatenate(v)) for m, v in bv.items()} for b, bv in kv.items()}
              for k, kv in pooled_raw.items()}
    fig_path = prediction_figure(fig_rows[: args.grid_examples], offsets, os.path.join(args.img_dir, "wm_predictions.png"),
                                 f"World-model predictions on held-out drives ({args.preset})")

    # ---------------------------------------------------------------- (c)
    renderer = ccs.Renderer(present, cfg.env)
    n_cand = args.rank_candidates or cfg.guidance.num_candidates
    rcfg = cfg.replace(guidance={"num_candidates": n_cand, "top_r": min(cfg.guidance.top_r, n_cand)})
    imagine = _imagine_fn(rcfg)
    cap, stride = cfg.guidance.db_capacity, cfg.guidance.db_stride
    h, w, _ = cfg.vae.latent_shape
    Fp, H = cfg.policy.context_frames, cfg.policy.horizon
    sample = jax.jit(lambda pp, ctx_, noise, k_: policy.sample_actions(pp, cfg.policy, ctx_, noise, k_))
    rank_raw = {c: {"rho": [], "top1_hit": []} for c in rank_costs}
    rank_town, n_states = {}, 0
    for t in tqdm(present, desc="(c) ranking", disable=args.quiet):
        sel = np.flatnonzero(data.town_mask(t))
        sub = data.select(sel)
        lat = lat_all[sel]
        widx = ds.window_index(sub.drive, sub.step, Fp, 0)
        widx = ep.even_subsample(widx[sub.step[widx] >= args.min_db_calls], args.rank_states)
        if widx.size == 0:
            continue
        n2, _, wi = ccs.load_nets(cfg, ["policy"], town=t, weights_dir=args.weights, random_init=args.random_init,
                                  seed=args.seed)
        weights[f"policy_{t}"] = wi["policy"]
        rank_town[t] = {c: {"rho": []} for c in rank_costs}
        for j, i in enumerate(widx):
            k = jax.random.fold_in(key, 7919 * (n_states + 1))
            k1, k2, k3 = jax.random.split(k, 3)
            ctx = jnp.asarray(lat[i - Fp + 1: i + 1])
            wps = sample(n2["policy"], ctx, jax.random.normal(k1, (n_cand, H, 2)), k2)
            pred_final = np.asarray(imagine(nets["world_model"], ctx, wps, k3))
            ends = np.asarray(guidance.end_poses(jnp.asarray(sub.poses[i]), wps))
            real_final = ccs.encode(nets["vae"], cfg, renderer(t, ends))
            db, valid = drive_database(lat, sub.step, int(i), stride, cap)
            for c in rank_costs:
                kk = cfg.guidance.top_k(h * w)
                np_ = np.asarray(ccs.novelty_of_spec(c, jnp.asarray(pred_final), jnp.asarray(db), jnp.asarray(valid), kk,
                                                 cfg.guidance.match_stride))
                nr = np.asarray(ccs.novelty_of_spec(c, jnp.asarray(real_final), jnp.asarray(db), jnp.asarray(valid), kk,
                                                cfg.guidance.match_stride))
                rho = ccs.spearman(np_, nr)
                rank_raw[c]["rho"].append(rho)
                rank_raw[c]["top1_hit"].append(top_quarter_hit(np_, nr))
                rank_town[t][c]["rho"].append(rho)
            n_states += 1
    cost_order = [dc] + [c for c in rank_costs if c != dc]
    ranking = {"states": n_states, "costs": cost_order,
               "pooled": {c: {m: ep._stats(v) for m, v in rank_raw[c].items()} for c in cost_order},
               "per_town": {t: {c: ep._stats(v["rho"]) for c, v in tv.items()} for t, tv in rank_town.items()},
               "raw": rank_raw}

    res = {"preset": args.preset, "towns": towns_list, "data": src,
           "weights": "random-init" if args.random_init else weights, "default_cost": dc,
           "device": ccs.device_name(), "git_commit": ccs.git_commit(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
           "settings": {"offsets": offsets, "max_windows": args.max_windows, "rank_states": args.rank_states,
                        "rank_candidates": n_cand, "db_stride": stride, "db_capacity": cap,
                        "rollout_stride": cfg.guidance.rollout_stride, "top_k": cfg.guidance.top_k(h * w),
                        "image_size": cfg.vae.image_size, "mean_latent_from": mean_src,
                        "heldout_frames": len(data), "sample_steps": cfg.world_model.sample_steps},
           "prediction": {"pooled": pooled, "per_town": per_town}, "ranking": ranking,
           "paths": {"figure": fig_path}}
    os.makedirs(args.out_dir, exist_ok=True)
    stem = os.path.join(args.out_dir, f"eval_world_model_{args.preset}")
    md = markdown(res)
    ccs.write_text(stem + ".md", md)
    ccs.write_json(stem + ".json", res)
    res["paths"].update({"markdown": stem + ".md", "json": stem + ".json"})
    if not args.quiet:
        print(md)
    print(f"wrote {stem}.md, {stem}.json, {fig_path}")
    return res


if __name__ == "__main__":
    main()
