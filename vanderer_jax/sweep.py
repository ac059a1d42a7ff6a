"""Batched, resumable experiment sweeps over (method, town, seed).

Each (method, town, seed, cost) result is one JSON file written atomically (temp file +
os.replace) with the config, the weights' hashes, the git commit and the machine; a rerun skips
finished runs (unless `force`), so an interrupted sweep loses at most the runs in flight.

All seeds of one (method, town) run together as ONE jitted, vmapped episode
(`jit(vmap(run_episode))` over start-pose keys, as purejaxrl sweeps seeds). The start pose of
seed s is drawn from `key(s)`, the same for every method, so methods are compared from the same
starts.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax import explore, pretrained
from vanderer_jax.atomic import atomic_write_json
from vanderer_jax.config import Preset


class RunSpec(NamedTuple):
    method: str
    town: str
    seed: int
    cost: str | None = None  # VCM cost override (None = the preset's default)

    @property
    def run_id(self) -> str:
        c = f"_{self.cost}" if self.cost else ""
        return f"{self.method}{c}_{self.town}_s{self.seed}"


def result_path(out_dir: str, spec: RunSpec) -> str:
    return os.path.join(out_dir, f"{spec.run_id}.json")


def seed_keys(seed: int):
    """(reset key, policy key) of a seed: the reset key fixes the start pose for every method."""
    base = jax.random.key(seed)
    return jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)


def _episode_fn(cfg: Preset, env, num_calls: int):
    def one(params, reset_key, key):
        state, _, trace = explore.run_episode(params, cfg, env, key, num_calls, reset_key=reset_key)
        return state.metrics, trace

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def run_group(params, cfg: Preset, env, seeds: list[int], num_calls: int):
    """Run several seeds of one (method, town) as one vmapped episode; host-side results."""
    rk, pk = zip(*(seed_keys(s) for s in seeds))
    fn = _episode_fn(cfg, env, num_calls)
    t0 = time.perf_counter()
    metrics, trace = fn(params, jnp.stack(rk), jnp.stack(pk))
    jax.block_until_ready(metrics)
    wall = time.perf_counter() - t0
    metrics = jax.tree.map(np.asarray, metrics)
    trace = jax.tree.map(np.asarray, trace)
    return metrics, trace, wall


def config_dict(cfg: Preset) -> dict:
    return dataclasses.asdict(cfg)


def pending(specs: Iterable[RunSpec], out_dir: str, force: bool) -> list[RunSpec]:
    return [s for s in specs if force or not os.path.exists(result_path(out_dir, s))]


def run_sweep(specs: list[RunSpec], base_cfg: Preset, out_dir: str, num_calls: int,
              force: bool = False, weights_dir: str | None = None, random_init: bool = False,
              keep_trace: bool = True, progress: bool = True, make_env=None):
    """Run every pending spec; returns the list of result dicts that now exist for `specs`."""
    from tqdm.auto import tqdm

    from vanderer_jax.env import make_env as default_make_env
    from vanderer_jax.explore_cli import git_commit
    from vanderer_jax.machine import machine_name

    make_env = make_env or default_make_env
    todo = pending(specs, out_dir, force)
    groups: dict[tuple, list[int]] = {}
    for s in todo:
        groups.setdefault((s.method, s.town, s.cost), []).append(s.seed)
    bar = tqdm(total=len(todo), disable=not progress, desc="sweep", unit="run")
    commit, machine = git_commit(), machine_name()
    for (method, town, cost), seeds in groups.items():
        g = {"strategy": method}
        if cost:
            g["cost"] = cost
        cfg = base_cfg.replace(guidance=g, env={"town": town})
        if random_init:
            params, hashes = pretrained.random_params(cfg, jax.random.key(0), method), "random-init"
        else:
            params, cfg, manifests = pretrained.load_params(cfg, method, town=town, weights_dir=weights_dir)
            hashes = {k: v.get("sha256", "?")[:16] for k, v in manifests.items()}
        env = make_env(town, cfg.env)
        bar.set_postfix_str(f"{method}{'/' + cost if cost else ''} {town} seeds={seeds}")
        metrics, trace, wall = run_group(params, cfg, env, seeds, num_calls)
        for i, seed in enumerate(seeds):
            spec = RunSpec(method, town, seed, cost)
            m = {k: float(v[i]) for k, v in metrics.items()}
            res = {
                "run_id": spec.run_id, "method": method, "town": town, "seed": seed,
                "cost": cfg.guidance.cost, "policy_calls": num_calls, "metrics": m,
                "wall_s_group": wall, "seeds_in_group": len(seeds),
                "seconds_per_call": wall / num_calls,
                "config": config_dict(cfg), "weights": hashes, "git_commit": commit,
                "machine": machine, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            }
            if keep_trace:
                res["trace"] = {
                    "area_m2": trace.area_m2[i].tolist(),
                    "path_length_m": trace.path_length_m[i].tolist(),
                    "positions": np.round(trace.positions[i].reshape(-1, 2), 2).tolist(),
                    "start_pose": trace.start_pose[i].tolist(),
                    "guided": trace.guided[i].astype(int).tolist(),
                    "executed_novelty": None,
                }
            atomic_write_json(result_path(out_dir, spec), res, sort_keys=False)
            bar.update(1)
    bar.close()
    return [json.load(open(result_path(out_dir, s))) for s in specs if os.path.exists(result_path(out_dir, s))]
