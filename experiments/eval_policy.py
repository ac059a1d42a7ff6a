"""Evidence for "Expert data, VAE, diffusion policies": VAE reconstruction and policy accuracy and safety.

On held-out expert drives of every town (collected here with `data/expert.py` from start poses
no training run used, or the held-out split of a data folder given by --data):

* VAE: PSNR (dB) of decode(encode(frame)) against the frame, and a PNG of original /
  reconstruction pairs (docs/img/vae_recon.png).
* Policies (ours = VAE latents -> context transformer -> UNet1D; NoMaD = EfficientNet frames):
  min-over-8-samples final-waypoint error (metres) against the expert's future positions at
  every held-out window (4 context frames + 8 future frames), and the best sample's sideways miss
  of the expert's final waypoint (lateral bias, + = left: a policy that keeps to one side).
* Collision rate: the policy driving alone (one random sample per call, strategy "random" for ours,
  "nomad" for NoMaD) for --pf-calls-per-start calls from --pf-starts start poses per town
  (`explore.run_episode`, all towns and starts of a policy vmapped in one compiled program, starts
  drawn as `sweep.run_sweep` draws them); PF = 100 x collision onsets / policy calls, pooled.

    python experiments/eval_policy.py --preset cpu                         # shipped weights
    python experiments/eval_policy.py --preset cpu --weights DIR --data DATA_DIR
    python experiments/eval_policy.py --preset tiny --random-init --towns town02 \
        --drives-per-town 1 --drive-calls 20 --pf-calls-per-start 0      # smoke test

Outputs: experiments/results/eval_policy/eval_policy_<preset>.md and .json (--out-dir), vae_recon.png
(--img-dir, default docs/img).
"""

from __future__ import annotations

import argparse
import dataclasses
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

import curiosity_cost_study as ccs  # noqa: E402  (shared: configs, nets, JSON, towns)
from vanderer_jax.config import Preset  # noqa: E402

HELDOUT_SEED = 7_000_003  # start poses of the held-out drives (training collections use round seeds)
ROOT = os.path.dirname(HERE)
IMG_DIR = os.path.join(ROOT, "docs", "img")
STRATEGY = {"ours": "random", "nomad": "nomad"}  # the policy driving alone: one random sample per call


# ============================================================================ held-out drives
def collect_heldout(cfg: Preset, towns_list, drives_per_town: int, calls: int, seed: int = HELDOUT_SEED,
                    progress: bool = True, arc_tangent_scale: float | None = None, lane_offset_m: float = 0.0):
    """Expert drives (`data.expert.drive_batch`, all towns in one batch) from held-out start poses,
    cut to their collision-free prefixes -> `data.dataset.ExpertData`. `arc_tangent_scale`: the
    expert's junction-arc shape (default: ExpertConfig's, the towns' own); `lane_offset_m`: the
    expert's line left of the lane centre (ExpertConfig.lane_offset_m), for a policy trained on
    data collected so."""
    from vanderer_jax.data import dataset as ds
    from vanderer_jax.data import expert
    from vanderer_jax.data.collect import make_env
    from vanderer_jax.data.planner import RoadGraph
    from vanderer_jax.env.towns import get_town

    arcs = {} if arc_tangent_scale is None else {"arc_tangent_scale": float(arc_tangent_scale)}
    ecfg = expert.ExpertConfig(horizon=cfg.policy.horizon, waypoint_spacing=cfg.policy.waypoint_spacing,
                               lane_offset_m=float(lane_offset_m), **arcs)
    town_objs = [get_town(t) for t in towns_list]
    env = make_env(list(towns_list), cfg.env, horizon=ecfg.horizon)
    poses, tidx = [], []
    for i, t in enumerate(town_objs):
        poses.append(expert.start_poses(t, seed + 101 * i, drives_per_town))
        tidx += [i] * drives_per_town
    poses = np.concatenate(poses)
    tidx = np.asarray(tidx, np.int32)
    from tqdm.auto import tqdm

    bar = tqdm(total=calls, desc="held-out expert drives", unit="call", disable=not progress)
    last = [0]

    def on_chunk(done):
        bar.update(done - last[0])
        last[0] = done

    rgb, pose, alive, _ = expert.drive_batch(env, town_objs, tidx, poses, calls, ecfg,
                                             np.random.default_rng([seed, 99]), env_cfg=cfg.env,
                                             chunk_calls=min(calls, 50), graphs=[RoadGraph.from_town(t) for t in town_objs],
                                             on_chunk=on_chunk)
    bar.close()
    parts = []
    for i, t in enumerate(towns_list):
        sel = np.flatnonzero(tidx == i)
        kept = expert.cut_drives(rgb[:, sel], pose[:, sel], alive[:, sel], ecfg)
        n = kept["frames"].shape[0]
        parts.append(dict(frames=kept["frames"], poses=kept["poses"],
                          drive=i * ds.DRIVE_STRIDE + kept["drive"].astype(np.int64), step=kept["step"],
                          town=np.full((n,), i, np.int32)))
    cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    return ds.ExpertData(frames=cat["frames"], poses=cat["poses"].astype(np.float32), drive=cat["drive"],
                         step=cat["step"].astype(np.int32), town=cat["town"], town_names=tuple(towns_list),
                         content_hash=f"heldout-seed{seed}" + (f"-lane{lane_offset_m:g}" if lane_offset_m else ""))


def save_data(data_dir: str, data, cfg: Preset) -> dict:
    """Write ExpertData as a data folder (`data.dataset` format: a shard per town + manifest), so
    another script can reuse the same held-out drives with --data DIR --split all."""
    from vanderer_jax.data import dataset as ds

    m = ds.new_manifest(cfg.env.image_size, list(data.town_names), json_safe(dataclasses.asdict(cfg.env)),
                        {"heldout": data.content_hash})
    for i, t in enumerate(data.town_names):
        sel = data.town == i
        m = ds.add_shard(m, ds.write_shard(data_dir, t, 0, i, data.frames[sel], data.poses[sel],
                                           (data.drive[sel] % ds.DRIVE_STRIDE).astype(np.int32), data.step[sel]))
    ds.write_manifest(data_dir, m)
    return m


def json_safe(d):
    import json

    return json.loads(json.dumps(d))


def heldout_data(cfg: Preset, towns_list, data_dir: str | None = None, split: str = "val",
                 drives_per_town: int = 4, calls: int = 80, seed: int = HELDOUT_SEED, progress: bool = True,
                 max_drives: int | None = None, save_to: str | None = None, arc_tangent_scale: float | None = None,
                 lane_offset_m: float = 0.0):
    """(ExpertData of the held-out drives, description). With `data_dir`: its `split` of the towns
    it has among `towns_list` (the last `max_drives` drives of each town when given); else freshly
    collected expert drives (with `arc_tangent_scale` / `lane_offset_m`: the expert's junction arcs
    and line, see `collect_heldout`)."""
    from vanderer_jax.data import dataset as ds

    if data_dir is not None and (arc_tangent_scale is not None or lane_offset_m):
        raise ValueError("arc_tangent_scale and lane_offset_m are for collected held-out drives, not with a data folder")
    if data_dir is None:
        data = collect_heldout(cfg, towns_list, drives_per_town, calls, seed, progress, arc_tangent_scale,
                               lane_offset_m)
        src = f"collected: {drives_per_town} expert drives x {calls} calls per town, start-pose seed {seed}"
        if arc_tangent_scale is not None:
            src += f", junction arcs {arc_tangent_scale:g}"
        if lane_offset_m:
            src += f", the expert {lane_offset_m:g} m left of the lane centre"
        if save_to:
            save_data(save_to, data, cfg)
    else:
        m = ds.read_manifest(data_dir)
        have = [t for t in towns_list if t in m["towns"] and any(r["town"] == t for r in m["shards"])]
        if not have:
            raise ValueError(f"{data_dir} has no shards of the towns {towns_list}")
        data = ds.load_expert_data(data_dir, towns=have, split=split)
        if max_drives and max_drives > 0:  # bound the work: the last `max_drives` drives of each town
            keep = np.zeros(len(data), bool)
            for ti in np.unique(data.town):
                ids = np.unique(data.drive[data.town == ti])[-max_drives:]
                keep |= np.isin(data.drive, ids)
            data = data.select(keep)
        src = f"{data_dir} ({split} split" + (f", at most {max_drives} drives per town)" if max_drives else ")")
    s = cfg.vae.image_size
    if len(data) and tuple(data.frames.shape[1:]) != (s, s, 3):
        raise ValueError(f"held-out frames are {data.frames.shape[1:]}, the VAE expects ({s}, {s}, 3): "
                         f"use data of that size or --image-size {data.frames.shape[1]}")
    return data, src


def town_names_present(data) -> list[str]:
    return [data.town_names[i] for i in sorted(np.unique(data.town).tolist())]


def even_subsample(idx, n: int):
    idx = np.asarray(idx)
    if n <= 0 or idx.size <= n:
        return idx
    return idx[np.round(np.linspace(0, idx.size - 1, n)).astype(int)]


# ============================================================================ VAE
@functools.lru_cache(maxsize=None)
def _recon_fn(vcfg):
    from vanderer_jax.nets import vae as vae_net

    def f(params, frames):
        rec = vae_net.vae_decode(params, vcfg, vae_net.vae_encode(params, vcfg, frames))
        x = frames.astype(jnp.float32) / 255.0
        mse = jnp.mean((rec - x) ** 2, axis=(1, 2, 3))
        return rec, 10.0 * jnp.log10(1.0 / jnp.maximum(mse, 1e-10))

    return jax.jit(f)


def vae_psnr(vae_params, cfg: Preset, frames, chunk: int = 32):
    """(PSNR dB per frame (N,), reconstructions uint8 (N, S, S, 3)); frames uint8, fixed-size chunks."""
    frames = np.asarray(frames)
    fn = _recon_fn(cfg.vae)
    ps, recs = [], []
    for s in range(0, frames.shape[0], chunk):
        x = frames[s:s + chunk]
        pad = chunk - x.shape[0]
        if pad:
            x = np.concatenate([x, np.repeat(x[-1:], pad, 0)])
        rec, p = fn(vae_params, jnp.asarray(x))
        ps.append(np.asarray(p)[: chunk - pad])
        recs.append((np.asarray(rec)[: chunk - pad] * 255.0 + 0.5).astype(np.uint8))
    if not ps:
        return np.zeros((0,)), frames[:0]
    return np.concatenate(ps), np.concatenate(recs)


def recon_figure(originals, recons, labels, path: str, title: str = "") -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(originals)
    fig, axes = plt.subplots(2, max(n, 1), figsize=(1.8 * max(n, 1), 4.0), squeeze=False)
    for j in range(n):
        for i, (img, what) in enumerate(((originals[j], "original"), (recons[j], "VAE"))):
            ax = axes[i][j]
            ax.imshow(img, interpolation="nearest")
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(what)
            if i == 0:
                ax.set_title(labels[j], fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ============================================================================ policy accuracy
def window_targets(poses, idx, horizon: int) -> np.ndarray:
    """Expert waypoints (n, H, 2): positions of frames i+1..i+H in the robot frame of frame i."""
    from vanderer_jax.data import dataset as ds

    p = jnp.asarray(poses)
    fut = p[jnp.asarray(idx)[:, None] + jnp.arange(1, horizon + 1)]
    cur = p[jnp.asarray(idx)][:, None, :]
    return np.asarray(ds.relative_pose(cur, fut)[..., :2])


@functools.lru_cache(maxsize=None)
def _sampler(kind: str, pcfg, samples: int, image_size: int | None):
    from vanderer_jax import policy

    def one(params, ctx, key):
        k_noise, k_chain = jax.random.split(key)
        noise = jax.random.normal(k_noise, (samples, pcfg.horizon, 2))
        if kind == "ours":
            return policy.sample_actions(params, pcfg, ctx, noise, k_chain)
        x = ctx.astype(jnp.float32) / 255.0
        if image_size is not None and x.shape[-2] != image_size:
            x = jax.image.resize(x, x.shape[:-3] + (image_size, image_size, 3), "linear")
        return policy.sample_actions_nomad(params, pcfg, x, noise, k_chain)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def sample_waypoints(kind: str, params, pcfg, contexts, key, samples: int = 8, chunk: int = 16) -> np.ndarray:
    """(n, samples, H, 2) waypoints of `samples` policy samples at each context (fixed-size chunks).
    contexts: latents (n, F, h, w, c) for "ours", uint8 frames (n, F, S, S, 3) for "nomad"."""
    fn = _sampler(kind, pcfg, samples, getattr(pcfg, "image_size", None) if kind == "nomad" else None)
    contexts = np.asarray(contexts)
    n = contexts.shape[0]
    keys = jax.random.split(key, max(n, 1))
    out = []
    for s in range(0, n, chunk):
        c, k = contexts[s:s + chunk], keys[s:s + chunk]
        pad = chunk - c.shape[0]
        if pad:
            c = np.concatenate([c, np.repeat(c[-1:], pad, 0)])
            k = jnp.concatenate([k, jnp.repeat(k[-1:], pad, 0)])
        out.append(np.asarray(fn(params, jnp.asarray(c), k))[: chunk - pad])
    return np.concatenate(out) if out else np.zeros((0, samples, pcfg.horizon, 2), np.float32)


def final_errors(pred, target) -> dict:
    """pred (n, S, H, 2), target (n, H, 2) -> per window: min / mean over samples of the final-waypoint
    error, and "lateral": the sideways miss of the best sample's final waypoint (robot frame, m,
    + = left of the expert's). The best sample takes the expert's exit, so its miss shows a policy
    that keeps to one side of the expert's line (a mean over all samples would mix in other exits)."""
    d = np.asarray(pred)[:, :, -1] - np.asarray(target)[:, None, -1]  # (n, S, 2)
    e = np.linalg.norm(d, axis=-1)  # (n, S)
    best = e.argmin(1)
    return {"min": e.min(1), "mean": e.mean(1), "lateral": d[np.arange(len(d)), best, 1]}


def _stats(v) -> dict:
    v = np.asarray(v, np.float64)
    v = v[np.isfinite(v)]
    if not v.size:
        return {"mean": float("nan"), "median": float("nan"), "n": 0}
    return {"mean": float(v.mean()), "median": float(np.median(v)), "n": int(v.size)}


# ============================================================================ collision rate
def collision_rates(results: list[dict]) -> dict:
    """Per (method, town): PF = 100 x collision onsets / policy calls pooled over the runs, plus
    the mean area (m^2) and APL (m) of the runs."""
    out: dict = {}
    for r in results:
        m = r["metrics"]
        d = out.setdefault(r["method"], {}).setdefault(r["town"], {"collisions": 0.0, "calls": 0.0, "area": [],
                                                                   "apl": [], "runs": 0})
        d["collisions"] += float(m["collisions"])
        d["calls"] += float(m["policy_calls"])
        d["area"].append(float(m["area_m2"]))
        d["apl"].append(float(m["apl_m"]))
        d["runs"] += 1
    for meth in out.values():
        for t, d in meth.items():
            meth[t] = {"pf_percent": 100.0 * d["collisions"] / d["calls"] if d["calls"] else float("nan"),
                       "collisions": d["collisions"], "policy_calls": d["calls"], "runs": d["runs"],
                       "area_m2_mean": float(np.mean(d["area"])), "apl_m_mean": float(np.mean(d["apl"]))}
    return out


class _FixedTownEnv:
    """A view of a multi-town env whose `reset(rng)` starts in one (traced) town, so that
    `explore.run_episode` can be vmapped over towns inside ONE compiled program."""

    def __init__(self, env, town_index):
        self._env, self._town = env, town_index

    def reset(self, rng):
        return self._env.reset(rng, town_index=self._town)

    def step(self, state, action):
        return self._env.step(state, action)

    def __getattr__(self, name):  # everything else as the env has it
        return getattr(self._env, name)


def collision_episodes(cfg: Preset, env, params_by_town: list, town_index, seeds, calls: int):
    """All (town, start) runs of one policy as one `jit(vmap(explore.run_episode))`: params are
    stacked over runs (each town its own fine-tuned nets), the start of seed s is drawn with
    `sweep.seed_keys(s)`, as `sweep.run_sweep` draws it. Returns the runs' final metrics (numpy)."""
    from vanderer_jax import explore
    from vanderer_jax.sweep import seed_keys

    rk, pk = zip(*(seed_keys(int(s)) for s in seeds))
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *params_by_town)

    def one(params, town, reset_key, key):
        state, _, _ = explore.run_episode(params, cfg, _FixedTownEnv(env, town), key, calls, reset_key=reset_key)
        return state.metrics

    fn = jax.jit(jax.vmap(one))
    metrics = fn(stacked, jnp.asarray(town_index, jnp.int32), jnp.stack(rk), jnp.stack(pk))
    return jax.tree.map(np.asarray, jax.block_until_ready(metrics))


def run_collisions(cfg: Preset, towns_list, starts: int, calls: int, weights_dir=None, random_init: bool = False,
                   methods=("ours", "nomad"), seed: int = 0, progress: bool = True) -> tuple[list[dict], dict]:
    """The policy driving alone (one random sample per call) from `starts` start poses per town,
    `calls` policy calls each: per-run result dicts (method = strategy name) and wall times."""
    from tqdm.auto import tqdm

    from vanderer_jax.env import make_env
    from vanderer_jax.guidance import GuidanceParams

    env = make_env(list(towns_list), cfg.env)
    runs, walls = [], {}
    for m in tqdm(methods, desc="collision runs", disable=not progress):
        strategy, net = STRATEGY[m], {"ours": "policy", "nomad": "nomad"}[m]
        mcfg = cfg.replace(guidance={"strategy": strategy})
        plist, tix, seeds = [], [], []
        for i, t in enumerate(towns_list):
            nets, _, _ = ccs.load_nets(cfg, ["vae", net], town=t, weights_dir=weights_dir, random_init=random_init,
                                       seed=seed)
            gp = GuidanceParams(vae=nets["vae"], **{net: nets[net]})
            for s in range(starts):
                plist.append(gp)
                tix.append(i)
                seeds.append(s)
        t0 = time.perf_counter()
        metrics = collision_episodes(mcfg, env, plist, tix, seeds, calls)
        walls[m] = time.perf_counter() - t0  # compile included
        for j, (ti, s) in enumerate(zip(tix, seeds)):
            runs.append({"method": strategy, "town": towns_list[ti], "seed": s,
                         "metrics": {k: float(v[j]) for k, v in metrics.items()}})
    return runs, walls


# ============================================================================ report
def markdown(res: dict) -> str:
    f = ccs._f
    st = res["settings"]
    lines = [f"# Expert data, VAE and diffusion policies ({res['preset']} preset)", "",
             f"Held-out data: {res['data']}. Weights: {res['weights']}. Device: {res['device']}. "
             f"{res['date']}, commit {res['git_commit'][:10]}.", "",
             "## VAE reconstruction", "",
             "| town | frames | PSNR mean (dB) | PSNR median (dB) |", "|---|---|---|---|"]
    for t, v in res["vae"]["per_town"].items():
        lines.append(f"| {t} | {v['n']} | {f(v['mean'])} | {f(v['median'])} |")
    a = res["vae"]["all"]
    lines += [f"| all | {a['n']} | {f(a['mean'])} | {f(a['median'])} |", "",
              f"Originals (top) and reconstructions (bottom): `{_rel(res['paths'].get('recon_png', ''))}`", "",
              f"## Policies: min-over-{st['samples']}-samples final-waypoint error (m) and collisions", "",
              f"Final waypoint = {st['horizon']} policy calls (~{st['horizon'] * st['spacing_m']:.0f} m) ahead. "
              f"PF = 100 x collision onsets / policy calls, policy driving alone (one random sample per call), "
              f"{st['pf_starts']} start poses x {st['pf_calls_per_start']} calls per town. Lateral bias = the "
              f"best sample's sideways miss of the final waypoint, mean over windows (+ = left of the expert's).", "",
              "| town | windows | ours minFDE mean | ours minFDE median | NoMaD minFDE mean | NoMaD minFDE median "
              "| ours lateral bias (m) | NoMaD lateral bias (m) "
              "| ours PF (%) | NoMaD PF (%) | ours area (m²) | NoMaD area (m²) |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    pf = res.get("collisions") or {}
    for t in res["towns"]:
        p = res["policy"].get(t, {})
        o, n = p.get("ours", {}).get("min_fde", {}), p.get("nomad", {}).get("min_fde", {})
        lo, ln = p.get("ours", {}).get("lateral_bias_m", {}), p.get("nomad", {}).get("lateral_bias_m", {})
        po, pn = pf.get("random", {}).get(t, {}), pf.get("nomad", {}).get(t, {})
        lines.append(f"| {t} | {o.get('n', 0)} | {f(o.get('mean'))} | {f(o.get('median'))} | {f(n.get('mean'))} "
                     f"| {f(n.get('median'))} | {f(lo.get('mean'))} | {f(ln.get('mean'))} "
                     f"| {f(po.get('pf_percent'), 1)} | {f(pn.get('pf_percent'), 1)} "
                     f"| {f(po.get('area_m2_mean'), 0)} | {f(pn.get('area_m2_mean'), 0)} |")
    if not pf:
        lines += ["", "*Collision runs skipped (--pf-calls-per-start 0).*"]
    if res["weights"] == "random-init":
        lines += ["", "*Random-init nets: a smoke test of the pipeline, not a result.*"]
    return "\n".join(lines) + "\n"


def _rel(path: str) -> str:
    """A path relative to the repository root when it is inside it (tables are committed)."""
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    return os.path.relpath(path, root) if path and os.path.abspath(path).startswith(root + os.sep) else path


def add_data_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", default=None, help="data folder (vanderer collect); default: collect held-out drives")
    p.add_argument("--split", default="val", choices=("val", "all", "train"), help="split of --data to use")
    p.add_argument("--drives-per-town", type=int, default=4,
                   help="held-out expert drives per town (collected; with --data: at most this many are used)")
    p.add_argument("--drive-calls", type=int, default=80, help="policy calls per held-out drive (collected)")
    p.add_argument("--max-windows", type=int, default=200, help="evaluated windows per town (evenly spread)")
    p.add_argument("--arc-tangent-scale", type=float, default=None, metavar="S",
                   help="collected held-out drives: the expert's junction-arc shape (ExpertConfig.arc_tangent_scale; "
                        "default the towns' own, 0.9); for a policy trained on data collected with another")
    p.add_argument("--lane-offset", type=float, default=0.0, metavar="M",
                   help="collected held-out drives: the expert M metres left of the lane centre "
                        "(ExpertConfig.lane_offset_m); for a policy trained on data collected so")
    p.add_argument("--img-dir", default=IMG_DIR, help="where the PNG figure goes (default docs/img)")
    p.add_argument("--save-data", default=None, help="write the collected held-out drives to this data folder "
                   "(reuse them with --data DIR --split all)")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    ccs.add_common_args(p)
    add_data_args(p)
    p.add_argument("--max-frames", type=int, default=512, help="frames per town for the VAE PSNR")
    p.add_argument("--samples", type=int, default=8, help="policy samples per window (min over them)")
    p.add_argument("--recon-examples", type=int, default=8)
    p.add_argument("--pf-starts", type=int, default=3, help="start poses per town for the collision rate")
    p.add_argument("--pf-calls-per-start", type=int, default=100, help="policy calls per start (0: skip)")
    p.add_argument("--methods", default="ours,nomad", help="policies to evaluate: ours, nomad")
    # the committed results live in their own folder (README links it)
    p.set_defaults(out_dir=os.path.join(os.path.dirname(os.path.abspath(__file__)), "results", "eval_policy"))
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if args.arc_tangent_scale is not None and not (args.arc_tangent_scale > 0 and args.data is None):
        p.error("--arc-tangent-scale must be > 0 and is for collected held-out drives (not with --data)")
    if args.lane_offset and not (abs(args.lane_offset) < 1.0 and args.data is None):
        p.error("--lane-offset must be in (-1, 1) m and is for collected held-out drives (not with --data)")
    if not methods or any(m not in STRATEGY for m in methods):
        raise ValueError(f"--methods must list some of {sorted(STRATEGY)}, got {args.methods!r}")
    from tqdm.auto import tqdm

    towns_list = ccs.parse_towns(args.towns)
    cfg = ccs.build_config(args.preset, args.image_size)
    nets, cfg, winfo = ccs.load_nets(cfg, ["vae"], weights_dir=args.weights, random_init=args.random_init,
                                     seed=args.seed)
    data, src = heldout_data(cfg, towns_list, args.data, args.split, args.drives_per_town, args.drive_calls,
                             progress=not args.quiet, max_drives=args.drives_per_town, save_to=args.save_data,
                             arc_tangent_scale=args.arc_tangent_scale, lane_offset_m=args.lane_offset)
    present = town_names_present(data)
    key = jax.random.key(args.seed)

    # --- VAE
    vae_res, examples = {"per_town": {}}, []
    all_psnr = []
    for t in tqdm(present, desc="VAE PSNR", disable=args.quiet):
        idx = even_subsample(np.flatnonzero(data.town_mask(t)), args.max_frames)
        ps, rec = vae_psnr(nets["vae"], cfg, data.frames[idx])
        vae_res["per_town"][t] = _stats(ps)
        all_psnr.append(ps)
        k = max(1, args.recon_examples // max(len(present), 1))
        for j in even_subsample(np.arange(len(idx)), k):
            examples.append((data.frames[idx[j]], rec[j], f"{t} {ps[j]:.1f} dB"))
    vae_res["all"] = _stats(np.concatenate(all_psnr) if all_psnr else [])
    examples = examples[: args.recon_examples]
    recon_png = recon_figure([e[0] for e in examples], [e[1] for e in examples], [e[2] for e in examples],
                             os.path.join(args.img_dir, "vae_recon.png"),
                             f"VAE reconstructions on held-out frames ({args.preset})")

    # --- policies
    pol, weights = {}, {"vae": winfo["vae"]}
    F, H = cfg.policy.context_frames, cfg.policy.horizon
    from vanderer_jax.data import dataset as ds

    for t in tqdm(present, desc="policy error", disable=args.quiet):
        sel = np.flatnonzero(data.town_mask(t))
        sub = data.select(sel)
        widx = even_subsample(ds.window_index(sub.drive, sub.step, F, H), args.max_windows)
        if widx.size == 0:
            pol[t] = {}
            continue
        target = window_targets(sub.poses, widx, H)
        offs = np.arange(-(F - 1), 1)
        need = np.unique((widx[:, None] + offs).ravel())  # encode only the context frames used
        lat = np.zeros((len(sub),) + tuple(cfg.vae.latent_shape), np.float32)
        lat[need] = ccs.encode(nets["vae"], cfg, sub.frames[need])
        out = {}
        for kind, net, pcfg in (("ours", "policy", cfg.policy), ("nomad", "nomad", cfg.nomad)):
            if kind not in methods:
                continue
            n2, _, wi = ccs.load_nets(cfg, [net], town=t, weights_dir=args.weights, random_init=args.random_init,
                                      seed=args.seed)
            weights[f"{net}_{t}"] = wi[net]
            obs = lat if kind == "ours" else sub.frames
            ctx = obs[widx[:, None] + offs]
            wp = sample_waypoints(kind, n2[net], pcfg, ctx, jax.random.fold_in(key, len(out)), args.samples)
            e = final_errors(wp, target)
            out[kind] = {"min_fde": _stats(e["min"]), "mean_fde": _stats(e["mean"]),
                         "lateral_bias_m": _stats(e["lateral"])}
        out["expert_final_distance_m"] = _stats(np.linalg.norm(target[:, -1], axis=-1))
        pol[t] = out

    # --- collisions
    coll, coll_info = None, None
    if args.pf_calls_per_start > 0:
        runs, walls = run_collisions(cfg, towns_list, args.pf_starts, args.pf_calls_per_start, args.weights,
                                     args.random_init, methods, args.seed, progress=not args.quiet)
        coll = collision_rates(runs)
        coll_info = {"runs": runs, "wall_s_compile_included": walls}

    from vanderer_jax.data.collect import town_hash
    from vanderer_jax.env.towns import TOWN_NAMES
    res = {"preset": args.preset, "towns": towns_list, "data": src, "town_hash": town_hash(TOWN_NAMES),
           "weights": "random-init" if args.random_init else weights,
           "device": ccs.device_name(), "git_commit": ccs.git_commit(), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
           "settings": {"methods": methods, "samples": args.samples, "horizon": H,
                        "spacing_m": cfg.policy.waypoint_spacing,
                        "pf_starts": args.pf_starts, "pf_calls_per_start": args.pf_calls_per_start,
                        "max_windows": args.max_windows, "max_frames": args.max_frames,
                        "image_size": cfg.vae.image_size, "heldout_frames": len(data)},
           "vae": vae_res, "policy": pol, "collisions": coll,
           "collision_runs": coll_info, "paths": {"recon_png": recon_png}}
    os.makedirs(args.out_dir, exist_ok=True)
    stem = os.path.join(args.out_dir, f"eval_policy_{args.preset}")
    md = markdown(res)
    ccs.write_text(stem + ".md", md)
    ccs.write_json(stem + ".json", res)
    res["paths"].update({"markdown": stem + ".md", "json": stem + ".json"})
    if not args.quiet:
        print(md)
    print(f"wrote {stem}.md, {stem}.json, {recon_png}")
    return res


if __name__ == "__main__":
    main()
