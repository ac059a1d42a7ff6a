"""The guided step: one pure function for every strategy, and its jitted form."""

from __future__ import annotations

import functools
import importlib

import jax

from vanderer_jax import strategies
from vanderer_jax.config import Preset
from vanderer_jax.guidance.blocks import GuidanceParams, Memory, _check_step_inputs


def _resolve(path: str):
    module, attr = path.split(":")
    return getattr(importlib.import_module(module), attr)


@functools.lru_cache(maxsize=None)
def step_function(name: str):
    """The step of the strategy `name` (its registry entry's "module:function")."""
    return _resolve(strategies.REGISTRY[name].step)


def init_memory(params: GuidanceParams, cfg: Preset) -> Memory:
    """The memory of a run's first call of `cfg.guidance.strategy`: an empty database, an
    N(0, I) distribution, zero calls, an empty context cache and the strategy's own state
    (its registry entry's `init_memory`)."""
    return _resolve(strategies.REGISTRY[cfg.guidance.strategy].init_memory)(params, cfg)


def guided_step(params: GuidanceParams, cfg: Preset, frames, memory: Memory, key, env=None,
                env_state=None, score_fn=None):
    """One policy call of `cfg.guidance.strategy` -> (waypoints (H, 2) robot frame, memory, StepInfo).

    Pure and traceable (`cfg` and `env` static); `make_guided_step` jits it, and the scan driver
    (`explore.run_episode`) calls it inside its scan. `frames`: (T+1, S, S, 3) uint8, oldest
    first, the current frame last (all encoded), or (S, S, 3) uint8, the newest frame only (the
    older context latents come from `memory.context`, which every call updates). The oracles
    read the simulator: pass `env=` and `env_state=`. `score_fn(waypoints (N, H, 2)) -> (N,)`
    scores the candidates in place of the strategy's own score (tests, external objectives)."""
    spec = strategies.REGISTRY[cfg.guidance.strategy]
    if spec.reads_env and (env is None or env_state is None):
        raise ValueError(f"strategy {spec.name!r} is a privileged diagnostic: pass env= and env_state=")
    _check_step_inputs(cfg, frames, memory)
    return step_function(spec.name)(params, cfg, frames, memory, key, env=env, env_state=env_state,
                                    score_fn=score_fn)


def make_guided_step(cfg: Preset, donate: bool = False, batched: bool = False, env=None,
                     score_fn=None):
    """A jitted step specialised to `cfg`: `step(params, frames, memory, key, env_state=None)`.

    `frames` as for `guided_step`: (T+1, S, S, 3) context frames, or (S, S, 3) the newest frame
    only (latent cache in `memory.context`; each form compiles once).

    `donate=True` lets XLA reuse the memory's buffers in place (the caller must not reuse the
    memory it passed in). `batched=True` vmaps over a leading environment axis of frames, memory,
    key and env_state (params shared). `env` is needed by the oracle strategies only.

    `score_fn(waypoints (N, H, 2)) -> (N,)`, if given, scores the candidate plans (higher =
    better) in place of the world model and the VCM (a synthetic or external objective; it is
    what tests use to check that a score moves the executed plan).
    """

    def guided_step_(params, frames, memory, key, env_state=None):
        return guided_step(params, cfg, frames, memory, key, env=env, env_state=env_state, score_fn=score_fn)

    fn = guided_step_
    fn.__name__ = fn.__qualname__ = "guided_step"  # what jax.log_compiles names it
    if batched:
        vfn = jax.vmap(fn, in_axes=(None, 0, 0, 0, 0))

        def batched_guided_step(params, frames, memory, key, env_state=None):
            return vfn(params, frames, memory, key, env_state)

        fn = batched_guided_step

    return jax.jit(fn, donate_argnums=(2,) if donate else ())


def needs_env(cfg: Preset) -> bool:
    """Whether the strategy's step reads the simulator (pass env= and env_state=)."""
    return strategies.REGISTRY[cfg.guidance.strategy].reads_env
