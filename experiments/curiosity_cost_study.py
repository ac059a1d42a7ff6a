"""The curiosity cost that finds unvisited places: which VCM cost tracks geometric novelty?

In every town: an expert route of ~`--route-m` metres (the road-graph planner and
`towns.route_polyline`, as the expert drives it), a database of VAE latents of the ego views
rendered every `--db-spacing` metres along it (`VandererEnv.render_pose`), and probe poses in six
categories:

  revisit        same place and heading as the route (jitter <= 2 m, heading within 3 degrees)
  turned         same place, heading turned 10-20 degrees
  other_lane     the lane beside the route (lateral offset = one lane width, ~3.5 m), same heading
  opposite       the route driven the other way (the lane beside it, heading reversed)
  cross_street   lanes of the other streets at a junction the route crossed (6-30 m beyond it)
  other_streets  lane poses of the town 10-300 m from the route (stratified over distance)

Each probe is scored by every cost of `matching` ("paper", "match_fraction", "unmatched_far",
"aligned_l2") against the town's database, with two kinds of query latent:

  vae  the VAE latent of the probe's rendered frame (what a perfect world model would predict)
  wm   the world model's prediction of the probe's latent (`world_model.predict`) from a context
       of 4 real frames taken along the probe's heading, the last one `--wm-offset` policy calls
       (x ~5 m) before the probe, and the action (dx, 0, 0) to the probe pose

Geometric novelty g = distance from the probe to the nearest database pose. Reported per cost and
query kind: Spearman rho(novelty, g), ROC-AUC (Mann-Whitney) of novelty separating same-heading
revisits from places > 50 m away, mean novelty per category, and the time per query-database
pair (CPU; GPU too when run on one). The recommended default cost is the one with the best AUC
on world-model predictions (AUC rounded to 2 decimals; ties broken by rho).

    python experiments/curiosity_cost_study.py --preset cpu                      # shipped weights
    python experiments/curiosity_cost_study.py --preset cpu --weights DIR
    python experiments/curiosity_cost_study.py --preset tiny --random-init --towns town02 \
        --route-m 60 --probes-per-category 4                                     # smoke test

Outputs (in --out-dir, default experiments/results): curiosity_cost_study_<preset>.md and .json,
curiosity_cost_<cost>_<preset>.png (novelty vs distance, coloured by category).
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from vanderer_jax import matching  # noqa: E402
from vanderer_jax.config import COSTS, GuidanceConfig, Preset, cost_spec, get_preset, parse_cost_spec  # noqa: E402
from vanderer_jax.machine import git_commit  # noqa: E402

CATEGORIES = ("revisit", "turned", "other_lane", "opposite", "cross_street", "other_streets")
LABELS = {"revisit": "same place & heading", "turned": "turned 10-20 deg", "other_lane": "other lane",
          "opposite": "opposite heading", "cross_street": "cross street at a visited junction",
          "other_streets": "other streets 10-300 m"}
COLORS = {"revisit": "tab:green", "turned": "tab:olive", "other_lane": "tab:cyan",
          "opposite": "tab:blue", "cross_street": "tab:orange", "other_streets": "tab:red"}
SOURCES = ("vae", "wm")
FAR_M = 50.0  # "places > 50 m away" of the AUC
VISITED = ("revisit", "turned", "other_lane", "opposite")  # views of the visited street itself
WM_SIGNAL_AUC = 0.6  # below this best AUC on world-model predictions, the recommendation is flagged
DIST_BINS = (10.0, 25.0, 50.0, 100.0, 200.0, 300.0)  # strata of the other_streets probes


# ============================================================================ statistics (numpy)
def rankdata(x) -> np.ndarray:
    """Ranks 1..n of x, ties given their average rank (float64)."""
    x = np.asarray(x, np.float64)
    order = np.argsort(x, kind="mergesort")
    xs = x[order]
    ranks = np.empty(x.shape[0], np.float64)
    i = 0
    n = x.shape[0]
    while i < n:
        j = i + 1
        while j < n and xs[j] == xs[i]:
            j += 1
        ranks[order[i:j]] = 0.5 * (i + j - 1) + 1.0
        i = j
    return ranks


def spearman(a, b) -> float:
    """Spearman's rho (Pearson correlation of average ranks) over the pairs where both are finite;
    NaN with fewer than 3 pairs or a constant variable."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 3:
        return float("nan")
    ra, rb = rankdata(a[ok]), rankdata(b[ok])
    ra -= ra.mean()
    rb -= rb.mean()
    den = math.sqrt(float(np.sum(ra * ra) * np.sum(rb * rb)))
    return float(np.sum(ra * rb) / den) if den > 0 else float("nan")


def roc_auc(negatives, positives) -> float:
    """ROC-AUC of a score that should be higher for `positives` than `negatives`: the
    Mann-Whitney U statistic / (n_pos n_neg), ties counting one half. NaN if a class is empty."""
    neg = np.asarray(negatives, np.float64)
    pos = np.asarray(positives, np.float64)
    neg, pos = neg[~np.isnan(neg)], pos[~np.isnan(pos)]
    if neg.size == 0 or pos.size == 0:
        return float("nan")
    r = rankdata(np.concatenate([pos, neg]))
    u = r[: pos.size].sum() - pos.size * (pos.size + 1) / 2.0
    return float(u / (pos.size * neg.size))


def probe_metrics(novelty, dist, category) -> dict:
    """rho(novelty, dist), AUC(revisit vs dist > FAR_M), AUC(any view of the visited street:
    revisit, turned, other lane, opposite vs dist > FAR_M) and per-category means of one score."""
    novelty = np.asarray(novelty, np.float64)
    dist = np.asarray(dist, np.float64)
    category = np.asarray(category)
    neg = novelty[category == "revisit"]
    pos = novelty[dist > FAR_M]
    cat = {}
    for c in CATEGORIES:
        v = novelty[(category == c) & np.isfinite(novelty)]
        cat[c] = float(v.mean()) if v.size else float("nan")
    seen = novelty[np.isin(category, VISITED)]
    return {"spearman_rho": spearman(novelty, dist), "auc_revisit_vs_far": roc_auc(neg, pos),
            "auc_visited_vs_far": roc_auc(seen, pos),
            "n_revisit": int(neg.size), "n_far": int(pos.size), "category_mean": cat,
            "nonfinite": int(np.sum(~np.isfinite(novelty)))}


def recommend(pooled: dict, source: str = "wm", costs=COSTS) -> str:
    """The cost with the best AUC on `source` (rounded to 2 decimals), ties broken by rho."""
    def key(c):
        m = pooled[source][c]
        auc, rho = m["auc_revisit_vs_far"], m["spearman_rho"]
        return (round(auc, 2) if np.isfinite(auc) else -1.0, rho if np.isfinite(rho) else -2.0)

    return max(costs, key=key)


# ============================================================================ configs and nets
def build_config(preset: str, image_size: int | None = None) -> Preset:
    """The preset, with VAE, env and NoMaD image sizes overridden by `image_size` (tiny runs)."""
    cfg = get_preset(preset)
    if image_size:
        if image_size % 16:
            raise ValueError(f"--image-size must divide by 16 (latent side even for patch size 2), got {image_size}")
        cfg = cfg.replace(vae={"image_size": image_size}, env={"image_size": image_size},
                          nomad={"image_size": image_size})
    return cfg


_NET_ORDER = ("vae", "policy", "world_model", "nomad")


def _net_init(name: str, cfg: Preset):
    from vanderer_jax import policy, world_model
    from vanderer_jax.nets import vae as vae_net

    ls = cfg.vae.latent_shape
    return {"vae": lambda k: vae_net.init_vae(k, cfg.vae),
            "policy": lambda k: policy.init_policy(k, cfg.policy, ls),
            "world_model": lambda k: world_model.init_world_model(k, cfg.world_model, ls),
            "nomad": lambda k: policy.init_nomad(k, cfg.nomad)}[name]


def _expected(name: str, cfg: Preset):
    return {"vae": None, "policy": cfg.policy, "world_model": cfg.world_model, "nomad": cfg.nomad}[name]


_TEMPLATES: dict = {}
_RANDOM: dict = {}


def load_nets(cfg: Preset, names, town: str | None = None, weights_dir: str | None = None,
              random_init: bool = False, seed: int = 0):
    """Nets `names` (subset of vae, policy, world_model, nomad) -> (dict name -> params, cfg, info).

    Trained: `weights.load_weights` (per-town file for policy/nomad when present); the VAE's
    manifest sets `cfg.vae.scale_factor`. Random: nets of the preset's sizes from a fixed key
    (the same nets in every town). `info[name]` is the weights' sha256 prefix or "random-init".
    """
    from vanderer_jax import weights as W

    out, info = {}, {}
    names = [n for n in _NET_ORDER if n in set(names)]
    if "vae" in names and not random_init:  # first: the scale factor is part of the config
        names = ["vae"] + [n for n in names if n != "vae"]
    for name in names:
        init = _net_init(name, cfg)
        if random_init:
            k = (name, cfg.vae, cfg.policy, cfg.world_model, cfg.nomad, seed)
            if k not in _RANDOM:
                _RANDOM[k] = init(jax.random.fold_in(jax.random.key(seed), _NET_ORDER.index(name)))
            out[name], info[name] = _RANDOM[k], "random-init"
            continue
        k = (name, cfg.vae.latent_shape, cfg.vae.channels, cfg.vae.latent_channels, cfg.policy,
             cfg.world_model, cfg.nomad)
        if k not in _TEMPLATES:
            _TEMPLATES[k] = jax.eval_shape(init, jax.random.key(0))
        per_town = name in ("policy", "nomad")
        params, manifest = W.load_weights(name, _TEMPLATES[k], town=town if per_town else None,
                                          expected_config=_expected(name, cfg), weights_dir=weights_dir)
        out[name] = jax.tree.map(jnp.asarray, params)
        info[name] = str(manifest.get("sha256", "?"))[:16]
        if name == "vae":
            scale = manifest.get("scale_factor") or (manifest.get("config") or {}).get("scale_factor")
            if scale:
                cfg = cfg.replace(vae={"scale_factor": float(scale)})
    return out, cfg, info


def with_sample_steps(cfg: Preset, steps: int | None) -> Preset:
    """cfg with WorldModelConfig.sample_steps = steps (None: unchanged). Applied after loading the
    weights: the number of DDIM steps is a sampling choice, not part of the trained net."""
    if not steps:
        return cfg
    if steps > cfg.world_model.num_train_timesteps:
        raise ValueError(f"--wm-sample-steps must be <= {cfg.world_model.num_train_timesteps}")
    return cfg.replace(world_model={"sample_steps": int(steps)})


def weights_available(names=("vae",), weights_dir: str | None = None) -> bool:
    from vanderer_jax import weights as W

    try:
        for n in names:
            W.weights_path(n, None, weights_dir)
    except FileNotFoundError:
        return False
    return True


# ============================================================================ rendering, encoding
class Renderer:
    """Ego views at arbitrary poses: one env over the given towns, `render_pose` jitted and
    vmapped over fixed-size chunks (one compile for every call)."""

    def __init__(self, town_names, env_cfg, chunk: int = 32):
        from vanderer_jax.env import make_env

        self.town_names = list(town_names)
        self.env = make_env(self.town_names, env_cfg)
        self.chunk = int(chunk)
        env = self.env
        self._fn = jax.jit(jax.vmap(lambda t, p: env.render_pose(t, p), in_axes=(None, 0)))

    def __call__(self, town, poses) -> np.ndarray:
        ti = self.town_names.index(town) if isinstance(town, str) else int(town)
        poses = np.asarray(poses, np.float32).reshape(-1, 3)
        out = []
        for s in range(0, poses.shape[0], self.chunk):
            p = poses[s:s + self.chunk]
            pad = self.chunk - p.shape[0]
            if pad:
                p = np.concatenate([p, np.repeat(p[-1:], pad, 0)])
            out.append(np.asarray(self._fn(jnp.int32(ti), jnp.asarray(p)))[: self.chunk - pad])
        s = self.env.cfg.image_size
        return np.concatenate(out) if out else np.zeros((0, s, s, 3), np.uint8)


def encode(vae_params, cfg: Preset, frames, chunk: int = 32) -> np.ndarray:
    """uint8 frames (N, S, S, 3) -> scaled VAE latents (N, h, w, c) (jitted, fixed-size chunks)."""
    from vanderer_jax.data import dataset as ds

    frames = np.asarray(frames)
    lead = frames.shape[:-3]
    z = ds.encode_latents(vae_params, cfg.vae, frames.reshape((-1,) + frames.shape[-3:]), chunk=chunk)
    return z.reshape(lead + z.shape[1:])


@functools.lru_cache(maxsize=None)
def _predict_fn(wcfg):
    from vanderer_jax import world_model

    def one(params, ctx, action, offset, key):
        return world_model.predict(params, wcfg, ctx, action, offset, key)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0, 0, 0)))


def predict_latents(wm_params, cfg: Preset, context, actions, offsets, key, chunk: int = 16) -> np.ndarray:
    """World-model predictions, vmapped over (N,) queries in fixed-size chunks: context latents
    (N, F, h, w, c), actions (N, 3) (dx, dy m, dyaw rad), offsets (N,) policy calls."""
    context = np.asarray(context, np.float32)
    actions = np.asarray(actions, np.float32)
    offsets = np.asarray(offsets, np.int32)
    n = context.shape[0]
    keys = jax.random.split(key, max(n, 1))
    fn = _predict_fn(cfg.world_model)
    out = []
    for s in range(0, n, chunk):
        sl = slice(s, s + chunk)
        c, a, o, k = context[sl], actions[sl], offsets[sl], keys[sl]
        pad = chunk - c.shape[0]
        if pad:
            c = np.concatenate([c, np.repeat(c[-1:], pad, 0)])
            a = np.concatenate([a, np.repeat(a[-1:], pad, 0)])
            o = np.concatenate([o, np.repeat(o[-1:], pad, 0)])
            k = jnp.concatenate([k, jnp.repeat(k[-1:], pad, 0)])
        out.append(np.asarray(fn(wm_params, jnp.asarray(c), jnp.asarray(a), jnp.asarray(o), k))[: chunk - pad])
    return np.concatenate(out) if out else np.zeros((0,) + context.shape[2:], np.float32)


# ============================================================================ geometry (numpy)
def _cum(p):
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _yaw_of(p):
    d = np.gradient(np.asarray(p, np.float64), axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def route_for_town(town, route_m: float, seed: int = 0) -> dict:
    """An expert route of ~route_m metres from a lane start pose (planner + route_polyline, as
    `data.expert.plan_route` plans it): {"xy" (n, 2) every 0.5 m, "yaw" (n,), "s" (n,) arc length}."""
    from vanderer_jax.data import expert, planner

    graph = planner.RoadGraph.from_town(town)
    rng = np.random.default_rng([int(seed), 31337])
    pose = town.start_poses(int(seed) + 1000, 1)[0]
    poly = expert.plan_route(town, graph, pose, float(route_m) + 10.0, rng, expert.ExpertConfig())
    s = _cum(poly)
    end = min(float(route_m), float(s[-1]))
    keep = s < end - 1e-6
    tail = np.array([[np.interp(end, s, poly[:, 0]), np.interp(end, s, poly[:, 1])]])
    xy = np.concatenate([np.asarray(poly[keep], np.float64), tail])  # ends exactly at route_m
    return {"xy": xy, "yaw": _yaw_of(xy), "s": np.concatenate([s[keep], [end]])}


def route_pose_at(route: dict, s) -> np.ndarray:
    """Poses (k, 3) on the route at arc lengths s (k,)."""
    s = np.clip(np.asarray(s, np.float64), 0.0, route["s"][-1])
    x = np.interp(s, route["s"], route["xy"][:, 0])
    y = np.interp(s, route["s"], route["xy"][:, 1])
    yaw = np.interp(s, route["s"], np.unwrap(route["yaw"]))
    return np.stack([x, y, yaw], -1)


def database_poses(route: dict, spacing: float) -> np.ndarray:
    return route_pose_at(route, np.arange(0.0, route["s"][-1] + 1e-6, spacing))


def lane_poses(town, step: float = 2.0) -> np.ndarray:
    """Poses (K, 3) every `step` metres along every directed lane, heading = driving direction."""
    out = []
    for pl in town.lane_polylines:
        pl = np.asarray(pl, np.float64)
        if pl.shape[0] < 2:
            continue
        c = _cum(pl)
        s = np.arange(1.0, c[-1] - 1.0, step)
        if s.size == 0:
            continue
        xy = np.stack([np.interp(s, c, pl[:, 0]), np.interp(s, c, pl[:, 1])], -1)
        d = np.stack([np.interp(s + 0.5, c, pl[:, 0]) - np.interp(s - 0.5, c, pl[:, 0]),
                      np.interp(s + 0.5, c, pl[:, 1]) - np.interp(s - 0.5, c, pl[:, 1])], -1)
        out.append(np.concatenate([xy, np.arctan2(d[:, 1], d[:, 0])[:, None]], -1))
    return np.concatenate(out) if out else np.zeros((0, 3))


def nearest_dist(xy, ref_xy) -> np.ndarray:
    """Distance of each point (k, 2) to the nearest of ref_xy (m, 2)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    ref = np.asarray(ref_xy, np.float64).reshape(-1, 2)
    d2 = np.sum((xy[:, None, :] - ref[None, :, :]) ** 2, -1)
    return np.sqrt(d2.min(1))


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _free(town, pose) -> bool:
    from vanderer_jax.env import towns

    x, y, yaw = (float(v) for v in pose)
    return 0.0 < x < town.extent and 0.0 < y < town.extent and not towns.car_collides(town, x, y, yaw)


def make_probes(town, route: dict, db_poses, n_per_cat: int, rng: np.random.Generator,
                categories=CATEGORIES, lane_width: float | None = None, dist_bins=DIST_BINS) -> dict:
    """Probe poses of the categories (see the module docstring).

    Returns {"poses" (P, 3), "category" (P,) str, "dist" (P,) m to the nearest database pose}.
    A category with no admissible pose (e.g. no cross street on the route) is left out.
    `dist_bins`: edges (m) of the distance strata of the other_streets probes (equal shares).
    """
    lw = float(lane_width if lane_width is not None else town.lane_width)
    L = float(route["s"][-1])
    db_xy = np.asarray(db_poses)[:, :2]
    poses, cats = [], []

    def along(n, shift_left=0.0, dyaw=lambda k: np.zeros(k), jitter=2.0, lateral=0.5, tries=20):
        got = []
        for _ in range(tries):
            k = n - len(got)
            if k <= 0:
                break
            s = rng.uniform(0.0, L, 2 * k)
            base = route_pose_at(route, s)
            du = rng.uniform(-jitter, jitter, s.size)
            dv = rng.uniform(-lateral, lateral, s.size)
            r = np.hypot(du, dv)
            f = np.minimum(1.0, jitter / np.maximum(r, 1e-9))  # total jitter <= `jitter` m
            du, dv = du * f, dv * f + shift_left
            c, sn = np.cos(base[:, 2]), np.sin(base[:, 2])
            x = base[:, 0] + c * du - sn * dv
            y = base[:, 1] + sn * du + c * dv
            yaw = _wrap(base[:, 2] + dyaw(s.size))
            for p in np.stack([x, y, yaw], -1):
                if len(got) < n and _free(town, p):
                    got.append(p)
        return got

    def turned(k):
        return rng.choice([-1.0, 1.0], k) * np.radians(rng.uniform(10.0, 20.0, k))

    def small(k):
        return np.radians(rng.uniform(-3.0, 3.0, k))

    lanes = lane_poses(town)
    g_lane = nearest_dist(lanes[:, :2], db_xy)
    # cross streets: lanes near a junction the route passed, roughly perpendicular to the route
    nodes = np.asarray(town.nodes, np.float64)
    rad = np.asarray(town.node_radius, np.float64)
    visited = np.flatnonzero(nearest_dist(nodes, route["xy"]) < rad + 2.0)
    r_xy = route["xy"]
    near_route = np.argmin(np.sum((lanes[:, None, :2] - r_xy[None, ::4]) ** 2, -1), 1) * 4
    cosang = np.abs(np.cos(lanes[:, 2] - route["yaw"][near_route]))
    if visited.size:
        dj = np.sqrt(np.min(np.sum((lanes[:, None, :2] - nodes[None, visited]) ** 2, -1), 1))
        jr = rad[visited][np.argmin(np.sum((lanes[:, None, :2] - nodes[None, visited]) ** 2, -1), 1)]
        cross_ok = (dj >= jr + 6.0) & (dj <= jr + 30.0) & (g_lane > 6.0) & (cosang < 0.5)
    else:
        cross_ok = np.zeros(lanes.shape[0], bool)

    for cat in categories:
        if cat == "revisit":
            got = along(n_per_cat, dyaw=small)
        elif cat == "turned":
            got = along(n_per_cat, dyaw=turned)
        elif cat == "other_lane":
            got = along(n_per_cat, shift_left=lw, dyaw=small, lateral=0.3)
        elif cat == "opposite":
            got = along(n_per_cat, shift_left=lw, dyaw=lambda k: np.pi + small(k), lateral=0.3)
        elif cat == "cross_street":
            idx = np.flatnonzero(cross_ok)
            got = list(lanes[rng.choice(idx, min(n_per_cat, idx.size), replace=False)]) if idx.size else []
        elif cat == "other_streets":
            ok = ~cross_ok & (g_lane >= dist_bins[0]) & (g_lane <= dist_bins[-1])
            bins = [np.flatnonzero(ok & (g_lane >= a) & (g_lane < b)) for a, b in zip(dist_bins[:-1], dist_bins[1:])]
            chosen: list[int] = []
            quota = n_per_cat
            live = [b for b in bins if b.size]
            # equal shares per distance stratum, leftovers to the strata that still have poses
            while quota > 0 and live:
                share = max(1, quota // len(live))
                nxt = []
                for b in live:
                    free = np.setdiff1d(b, chosen)
                    take = min(share, free.size, quota)
                    if take:
                        chosen += list(rng.choice(free, take, replace=False))
                        quota -= take
                    if free.size > take:
                        nxt.append(b)
                live = nxt
            got = list(lanes[np.asarray(chosen, int)]) if chosen else []
        else:
            raise ValueError(f"unknown probe category {cat!r}; choose from {CATEGORIES}")
        poses += got
        cats += [cat] * len(got)
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    return {"poses": poses, "category": np.asarray(cats, dtype=object).astype(str),
            "dist": nearest_dist(poses[:, :2], db_xy) if len(poses) else np.zeros(0)}


def context_poses(poses, offset: int, spacing: float, frames: int = 4) -> np.ndarray:
    """(P, 3) probe poses -> (P, frames, 3) poses behind each probe along its heading (oldest
    first), the last `offset` x `spacing` metres before it, consecutive ones `spacing` apart."""
    poses = np.asarray(poses, np.float64)
    back = (offset + np.arange(frames - 1, -1, -1)) * spacing  # (frames,)
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    x = poses[:, None, 0] - back[None] * c[:, None]
    y = poses[:, None, 1] - back[None] * s[:, None]
    yaw = np.repeat(poses[:, None, 2], frames, 1)
    return np.stack([x, y, yaw], -1)


# ============================================================================ scoring and timing
def split_spec(spec: str) -> tuple[str, str]:
    """A study row "cost" or "cost+descriptor" -> (cost, descriptor); descriptor default "patch"."""
    f = parse_cost_spec(spec)
    return f["cost"], f["descriptor"]


def parse_costs(text: str) -> tuple[str, ...]:
    specs = tuple(s.strip() for s in text.split(",") if s.strip())
    for s in specs:
        split_spec(s)
    if not specs:
        raise ValueError("--costs names no cost")
    return specs


def novelty_of_spec(spec: str, q, db, valid, k: int, stride: int, pair_batch=None):
    """`matching.novelty` of a cost spec COST[+DESCRIPTOR]: descriptors applied to both sides."""
    cost, desc = split_spec(spec)
    q, db = (matching.descriptors_for_cost(x, cost, desc) for x in (q, db))
    return matching.novelty(q, db, valid, k, cost=cost, stride=stride, pair_batch=pair_batch)


def novelty_scores(queries, database, cfg: Preset, costs=COSTS) -> dict:
    """{cost spec: (P,) novelty of each query latent against the whole database}."""
    q = jnp.asarray(queries, jnp.float32)
    db = jnp.asarray(database, jnp.float32)
    h, w, _ = db.shape[1:]
    valid = jnp.ones((db.shape[0],), bool)
    k = cfg.guidance.top_k(h * w)
    return {c: np.asarray(novelty_of_spec(c, q, db, valid, k, cfg.guidance.match_stride)) for c in costs}


def time_costs(queries, database, cfg: Preset, costs=COSTS, repeats: int = 3, max_queries: int = 32,
               backends=None) -> dict:
    """Seconds per (query, database entry) pair of `matching.novelty`, median of `repeats` after
    a warm-up (compile excluded): {backend: {cost: us per pair}}; cpu always, the default backend
    too when it is an accelerator."""
    backends = backends or (["cpu"] + ([jax.default_backend()] if jax.default_backend() != "cpu" else []))
    q0 = np.asarray(queries, np.float32)[:max_queries]
    db0 = np.asarray(database, np.float32)
    h, w, c = db0.shape[1:]
    k = cfg.guidance.top_k(h * w)
    out = {}
    for be in backends:
        dev = jax.devices(be)[0]
        q, db = jax.device_put(q0, dev), jax.device_put(db0, dev)
        valid = jax.device_put(np.ones((db0.shape[0],), bool), dev)
        res = {}
        for cost in costs:
            pb = matching.default_pair_batch(split_spec(cost)[0], h, w, c * 9, backend=be)  # 9c: widest descriptor

            def run():
                return novelty_of_spec(cost, q, db, valid, k, cfg.guidance.match_stride, pb).block_until_ready()

            run()
            ts = []
            for _ in range(max(1, repeats)):
                t0 = time.perf_counter()
                run()
                ts.append(time.perf_counter() - t0)
            res[cost] = 1e6 * float(np.median(ts)) / (q0.shape[0] * db0.shape[0])
        out[be] = {"device": dev.device_kind, "us_per_pair": res}
    return out


# ============================================================================ the study
def study_town(town_name: str, renderer: Renderer, nets: dict, cfg: Preset, *, route_m: float,
               n_per_cat: int, db_spacing: float = 5.0, wm_offset: int = 1, seed: int = 0,
               categories=CATEGORIES, costs=COSTS, use_wm: bool = True, progress: bool = True) -> dict:
    """One town: route, database, probes, VAE (and WM) latents, novelty of every cost."""
    from tqdm.auto import tqdm

    from vanderer_jax.env import towns

    town = towns.get_town(town_name)
    rng = np.random.default_rng([int(seed), sum(map(ord, town_name))])
    route = route_for_town(town, route_m, seed)
    db_poses = database_poses(route, db_spacing)
    probes = make_probes(town, route, db_poses, n_per_cat, rng, categories)
    bar = tqdm(total=5 if use_wm else 3, desc=f"{town_name}", disable=not progress, leave=False)
    db_lat = encode(nets["vae"], cfg, renderer(town_name, db_poses))
    bar.update(1)
    probe_lat = encode(nets["vae"], cfg, renderer(town_name, probes["poses"]))
    bar.update(1)
    scores = {"vae": novelty_scores(probe_lat, db_lat, cfg, costs)}
    bar.update(1)
    info = {}
    if use_wm:
        spacing = cfg.env.cruise_speed * cfg.env.sim_dt * cfg.env.substeps  # metres per policy call
        F = cfg.world_model.context_frames
        ctx_poses = context_poses(probes["poses"], wm_offset, spacing, F)
        ctx_frames = renderer(town_name, ctx_poses.reshape(-1, 3))
        ctx_lat = encode(nets["vae"], cfg, ctx_frames).reshape((len(probes["poses"]), F) + db_lat.shape[1:])
        bar.update(1)
        n = len(probes["poses"])
        actions = np.tile(np.array([[wm_offset * spacing, 0.0, 0.0]], np.float32), (n, 1))
        key = jax.random.fold_in(jax.random.key(seed), sum(map(ord, town_name)))
        pred = predict_latents(nets["world_model"], cfg, ctx_lat, actions, np.full((n,), wm_offset), key)
        scores["wm"] = novelty_scores(pred, db_lat, cfg, costs)
        bar.update(1)
        blocked = np.array([not _free(town, p) for p in ctx_poses.reshape(-1, 3)]).reshape(n, F)
        info = {"wm_context_spacing_m": spacing, "wm_context_in_obstacle_fraction": float(np.mean(blocked)),
                "wm_context_in_obstacle_by_category": {c: float(np.mean(blocked[probes["category"] == c]))
                                                       for c in categories if np.any(probes["category"] == c)},
                "wm_latent_mse_vs_rendered": float(np.mean((pred - probe_lat) ** 2))}
    bar.close()
    return {"town": town_name, "route_m": float(route["s"][-1]), "db_frames": int(len(db_poses)),
            "db_poses": db_poses, "probes": probes, "scores": scores, "db_latents": db_lat,
            "probe_latents": probe_lat, "info": info,
            "counts": {c: int(np.sum(probes["category"] == c)) for c in categories}}


def summarize(towns_out: list[dict], costs=COSTS) -> tuple[dict, dict]:
    """(per-town metrics, pooled metrics): {town: {source: {cost: probe_metrics}}}."""
    per_town, pooled = {}, {}
    sources = [s for s in SOURCES if all(s in t["scores"] for t in towns_out)]
    for t in towns_out:
        per_town[t["town"]] = {s: {c: probe_metrics(t["scores"][s][c], t["probes"]["dist"], t["probes"]["category"])
                                   for c in costs} for s in t["scores"]}
    dist = np.concatenate([t["probes"]["dist"] for t in towns_out])
    cat = np.concatenate([t["probes"]["category"] for t in towns_out])
    for s in sources:
        pooled[s] = {c: probe_metrics(np.concatenate([t["scores"][s][c] for t in towns_out]), dist, cat)
                     for c in costs}
    return per_town, pooled


def _f(x, d=2):
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def markdown(res: dict) -> str:
    costs, pooled, st = res["costs"], res["pooled"], res["settings"]
    lines = [f"# Curiosity cost study ({res['preset']} preset)", "",
             f"Towns: {', '.join(res['towns'])}. Route ~{st['route_m']:.0f} m per town, database = VAE latents "
             f"every {st['db_spacing_m']:g} m along it; {st['probes_per_category']} probes per category; "
             f"{st['image_size']}px renders. World-model queries: context of 4 real frames along the probe's "
             f"heading, the last {st['wm_offset']} policy call(s) before it, {st.get('wm_sample_steps', '?')} DDIM steps. Weights: {res['weights']}. "
             f"Device: {res['device']}. {res['date']}, commit {res['git_commit'][:10]}.", "",
             f"rho = Spearman(novelty, distance to the nearest database pose); AUC = ROC-AUC of novelty, "
             f"same-heading revisits vs places > {FAR_M:g} m away; AUC seen = the same for every view of the "
             "visited street (same place, turned, other lane, opposite heading) vs places > "
             f"{FAR_M:g} m away. Then the mean novelty per probe category (pooled over towns).", ""]
    head = ["cost", "query", "rho", "AUC", "AUC seen"] + [LABELS[c] for c in CATEGORIES]
    timing = res.get("timing", {})
    for be in timing:
        head.append(f"{be.upper()} us/pair")
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for c in costs:
        for s in pooled:
            m = pooled[s][c]
            row = [f"`{c}`" + (" (literal)" if c == "paper" else ""), "rendered (VAE)" if s == "vae" else "world model",
                   _f(m["spearman_rho"]), _f(m["auc_revisit_vs_far"]), _f(m["auc_visited_vs_far"])]
            row += [_f(m["category_mean"].get(k), 3) for k in CATEGORIES]
            for be in timing:
                row.append(_f(timing[be]["us_per_pair"][c], 1))
            lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Per town (rho / AUC):", ""]
    head = ["town", "DB frames", "probes"] + [f"`{c}` {s}" for c in costs for s in pooled]
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for town, m in res["per_town"].items():
        t = res["towns_info"][town]
        row = [town, str(t["db_frames"]), str(sum(t["counts"].values()))]
        row += [f"{_f(m[s][c]['spearman_rho'])} / {_f(m[s][c]['auc_revisit_vs_far'])}" for c in costs for s in pooled]
        lines.append("| " + " | ".join(row) + " |")
    rec = res["recommended_default"]
    src = "world-model predictions" if "wm" in pooled else "rendered latents (no world model run)"
    if res.get("warning"):
        lines += ["", f"**Warning:** {res['warning']}"]
    key_src = "wm" if "wm" in pooled else "vae"
    best = {k: max(costs, key=lambda c: np.nan_to_num(pooled[key_src][c][k], nan=-9.0))
            for k in ("spearman_rho", "auc_visited_vs_far")}
    lines += ["", f"**Recommended default cost: `{rec}`** (best AUC on {src}, ties broken by rho). "
              f"Current `GuidanceConfig().cost`: `{res['current_default']}`. On the same queries the best rho is "
              f"`{best['spearman_rho']}`'s and the best AUC seen `{best['auc_visited_vs_far']}`'s.", ""]
    if res["weights"] == "random-init":
        lines += ["*Random-init nets: a smoke test of the pipeline, not a result.*", ""]
    return "\n".join(lines)


def scatter(res_towns: list[dict], costs, path_fmt: str, title: str = "") -> list[str]:
    """One PNG per cost: novelty vs distance to the nearest DB pose, coloured by category."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    dist = np.concatenate([t["probes"]["dist"] for t in res_towns])
    cat = np.concatenate([t["probes"]["category"] for t in res_towns])
    sources = [s for s in SOURCES if all(s in t["scores"] for t in res_towns)]
    for c in costs:
        fig, axes = plt.subplots(1, len(sources), figsize=(5.2 * len(sources), 4.0), squeeze=False, sharey=True)
        for ax, s in zip(axes[0], sources):
            nov = np.concatenate([t["scores"][s][c] for t in res_towns])
            for k in CATEGORIES:
                sel = (cat == k) & np.isfinite(nov)
                if sel.any():
                    ax.scatter(np.maximum(dist[sel], 0.1), nov[sel], s=10, alpha=0.7, c=COLORS[k], label=LABELS[k])
            m = probe_metrics(nov, dist, cat)
            ax.set_xscale("log")
            ax.axvline(FAR_M, color="grey", lw=0.8, ls="--")
            ax.set_xlabel("distance to the nearest database pose (m)")
            ax.set_title(f"{'rendered (VAE)' if s == 'vae' else 'world model'}: rho {_f(m['spearman_rho'])}, "
                         f"AUC {_f(m['auc_revisit_vs_far'])}", fontsize=9)
        axes[0][0].set_ylabel(f"novelty ({c})")
        axes[0][-1].legend(fontsize=7, loc="best")
        fig.suptitle(f"cost {c!r} {title}", fontsize=10)
        fig.tight_layout()
        p = path_fmt.format(cost=c)
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def device_name() -> str:
    d = jax.devices()[0]
    return f"{d.platform}:{d.device_kind}"


def parse_towns(spec: str) -> list[str]:
    from vanderer_jax.env.towns import TOWN_NAMES

    names = list(TOWN_NAMES) if spec.strip() in ("", "all") else [t.strip() for t in spec.split(",") if t.strip()]
    for t in names:
        if t not in TOWN_NAMES:
            raise ValueError(f"unknown town {t!r}; valid: {', '.join(TOWN_NAMES)} or 'all'")
    return names


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return round(v, 6) if math.isfinite(v) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.str_):
        return str(x)
    return x


def write_json(path: str, obj) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.tmp.{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(_jsonable(obj), f, indent=1)
    os.replace(tmp, path)


def write_text(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)


def add_common_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--preset", default="cpu", help="paper | cpu | tiny (default cpu)")
    p.add_argument("--towns", default="all", help="comma-separated towns or 'all'")
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped vanderer_jax/weights)")
    p.add_argument("--random-init", action="store_true", help="untrained nets of the preset's sizes (smoke test)")
    p.add_argument("--image-size", type=int, default=None, help="override VAE/env/NoMaD image size (tiny runs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out-dir", default=os.path.join(HERE, "results"), help="where tables/JSON/plots go")
    p.add_argument("--quiet", action="store_true", help="no progress bars")


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(p)
    p.add_argument("--route-m", type=float, default=300.0, help="route length per town (m)")
    p.add_argument("--db-spacing", type=float, default=5.0, help="metres between database frames")
    p.add_argument("--probes-per-category", type=int, default=40)
    p.add_argument("--wm-offset", type=int, default=1,
                   help="policy calls between the last context frame and the probe (x ~5 m)")
    p.add_argument("--no-wm", action="store_true", help="rendered latents only (no world model)")
    p.add_argument("--wm-sample-steps", type=int, default=None,
                   help="override WorldModelConfig.sample_steps (DDIM steps per prediction) after loading")
    p.add_argument("--timing-repeats", type=int, default=3)
    p.add_argument("--tag", default="", help="suffix of the output file names (e.g. _offset4)")
    p.add_argument("--costs", default=",".join(COSTS),
                   help="rows: COST or COST+DESCRIPTOR (config.DESCRIPTORS), e.g. "
                        "'paper,match_fraction,unmatched_far+neighbourhood'")
    args = p.parse_args(argv)
    costs = parse_costs(args.costs)
    from tqdm.auto import tqdm

    towns_list = parse_towns(args.towns)
    cfg = build_config(args.preset, args.image_size)
    if args.wm_offset < 1 or args.wm_offset > cfg.world_model.max_offset:
        raise ValueError(f"--wm-offset must be in 1..{cfg.world_model.max_offset} (WorldModelConfig.max_offset)")
    names = ["vae"] + ([] if args.no_wm else ["world_model"])
    nets, cfg, winfo = load_nets(cfg, names, weights_dir=args.weights, random_init=args.random_init, seed=args.seed)
    cfg = with_sample_steps(cfg, args.wm_sample_steps)
    renderer = Renderer(towns_list, cfg.env)
    outs = []
    for t in tqdm(towns_list, desc="towns", disable=args.quiet):
        outs.append(study_town(t, renderer, nets, cfg, route_m=args.route_m, n_per_cat=args.probes_per_category,
                               db_spacing=args.db_spacing, wm_offset=args.wm_offset, seed=args.seed,
                               use_wm=not args.no_wm, progress=not args.quiet, costs=costs))
    per_town, pooled = summarize(outs, costs)
    timing = time_costs(outs[0]["probe_latents"], outs[0]["db_latents"], cfg, costs, repeats=args.timing_repeats)
    rec = recommend(pooled, "wm" if "wm" in pooled else "vae", costs)
    rec_vae = recommend(pooled, "vae", costs)
    warning = None
    if "wm" in pooled:
        best_wm = max(np.nan_to_num(pooled["wm"][c]["auc_revisit_vs_far"], nan=0.0) for c in costs)
        if best_wm < WM_SIGNAL_AUC:
            warning = (f"no cost separates revisits from far places on world-model predictions (best AUC "
                       f"{best_wm:.2f} < {WM_SIGNAL_AUC}): the predictions carry no place signal, so the "
                       f"recommendation above is not meaningful; on rendered latents the rule picks `{rec_vae}`.")
    weights = "random-init" if args.random_init else winfo
    res = {
        "preset": args.preset, "towns": towns_list, "costs": list(costs),
        "settings": {"route_m": args.route_m, "db_spacing_m": args.db_spacing,
                     "probes_per_category": args.probes_per_category, "image_size": cfg.vae.image_size,
                     "wm_offset": args.wm_offset, "wm_sample_steps": cfg.world_model.sample_steps, "top_k": cfg.guidance.top_k(cfg.vae.latent_size ** 2),
                     "match_stride": cfg.guidance.match_stride, "seed": args.seed, "far_m": FAR_M,
                     "vae_scale_factor": cfg.vae.scale_factor},
        "weights": weights, "device": device_name(), "git_commit": git_commit(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "pooled": pooled, "per_town": per_town, "timing": timing,
        "recommended_default": rec, "recommended_on_rendered": rec_vae, "warning": warning,
        "current_default": cost_spec(GuidanceConfig()),
        "towns_info": {o["town"]: {"db_frames": o["db_frames"], "route_m": o["route_m"], "counts": o["counts"],
                                   **o["info"]} for o in outs},
        "probes": {o["town"]: {"poses": np.round(o["probes"]["poses"], 3), "category": o["probes"]["category"],
                               "dist_m": np.round(o["probes"]["dist"], 3), "novelty": o["scores"]} for o in outs},
    }
    os.makedirs(args.out_dir, exist_ok=True)
    stem = os.path.join(args.out_dir, f"curiosity_cost_study_{args.preset}{args.tag}")
    md = markdown(res)
    write_text(stem + ".md", md)
    write_json(stem + ".json", res)
    res["plots"] = scatter(outs, costs, os.path.join(args.out_dir, f"curiosity_cost_{{cost}}_{args.preset}{args.tag}.png"),
                           title=f"({args.preset}, {', '.join(towns_list)})")
    res["paths"] = {"markdown": stem + ".md", "json": stem + ".json"}
    if not args.quiet:
        print(md)
    print(f"recommended default cost: {rec} (current default: {cost_spec(GuidanceConfig())})")
    if warning:
        print("WARNING:", warning)
    print(f"wrote {stem}.md, {stem}.json and {len(res['plots'])} plots")
    return res


if __name__ == "__main__":
    main()
