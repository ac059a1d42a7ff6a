"""Cross-entropy method over a diagonal Gaussian, as pure functions over a NamedTuple state.

Guidance keeps one `CEMState` over the diffusion policy's flattened initial noise per
environment, across policy calls (reset every P calls): `sample` proposes candidates, the
caller scores them (novelty, higher = better) and `update` refits the Gaussian to the elites.
Everything is plain jnp with static `n` / `top_r`, so it jits and vmaps over environments.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class CEMState(NamedTuple):
    mean: jax.Array  # (dim,)
    std: jax.Array  # (dim,)


def _check_state(state: CEMState) -> int:
    if jnp.ndim(state.mean) != 1 or jnp.shape(state.std) != jnp.shape(state.mean):
        raise ValueError(f"CEMState needs mean and std of one shape (dim,), got "
                         f"{jnp.shape(state.mean)} and {jnp.shape(state.std)}")
    return state.mean.shape[0]


def init(dim: int, init_std: float = 1.0) -> CEMState:
    """N(0, init_std^2 I) over `dim` dimensions (init_std = 1: the policy's own noise prior)."""
    if not (isinstance(dim, (int, np.integer)) and dim >= 1):
        raise ValueError(f"dim must be an int >= 1, got {dim!r}")
    if not init_std > 0:
        raise ValueError(f"init_std must be > 0, got {init_std!r}")
    return CEMState(jnp.zeros((dim,), jnp.float32), jnp.full((dim,), init_std, jnp.float32))


def sample(state: CEMState, key: jax.Array, n: int) -> jax.Array:
    """n draws (n, dim) from N(mean, diag(std^2))."""
    dim = _check_state(state)
    if not (isinstance(n, (int, np.integer)) and n >= 1):
        raise ValueError(f"n must be an int >= 1, got {n!r}")
    return _sample(state, key, int(n))


@partial(jax.jit, static_argnames="n")
def _sample(state: CEMState, key: jax.Array, n: int) -> jax.Array:
    z = jax.random.normal(key, (n,) + state.mean.shape, state.mean.dtype)
    return state.mean + state.std * z


def update(state: CEMState, samples: jax.Array, scores: jax.Array, top_r: int, min_std: float) -> CEMState:
    """Refit to the top_r highest-scoring samples: mean and (population) std of the elites, std
    floored at min_std. Non-finite scores count as -inf and such samples are never elites: if
    fewer than top_r scores are finite, only the finite ones are used; if none is, the state is
    returned unchanged (nothing was learnt, e.g. an empty curiosity database)."""
    dim = _check_state(state)
    if jnp.ndim(samples) != 2 or samples.shape[1] != dim:
        raise ValueError(f"samples must be (n, dim={dim}), got {jnp.shape(samples)}")
    n = samples.shape[0]
    if jnp.shape(scores) != (n,):
        raise ValueError(f"scores must be ({n},), one per sample, got {jnp.shape(scores)}")
    if not (isinstance(top_r, (int, np.integer)) and 1 <= top_r <= n):
        raise ValueError(f"top_r must be an int in [1, n={n}], got {top_r!r}")
    if isinstance(min_std, (int, float)) and not min_std >= 0:
        raise ValueError(f"min_std must be >= 0, got {min_std!r}")
    return _update(state, samples, scores, int(top_r), min_std)


@partial(jax.jit, static_argnames="top_r")
def _update(state: CEMState, samples: jax.Array, scores: jax.Array, top_r: int, min_std) -> CEMState:
    finite = jnp.isfinite(scores)
    s = jnp.where(finite, scores, -jnp.inf)
    _, idx = jax.lax.top_k(s, top_r)
    w = finite[idx].astype(samples.dtype)[:, None]  # elites that really are elites
    count = jnp.sum(w)
    elites = samples[idx]
    mean = jnp.sum(w * elites, axis=0) / jnp.maximum(count, 1.0)
    var = jnp.sum(w * jnp.square(elites - mean), axis=0) / jnp.maximum(count, 1.0)
    std = jnp.maximum(jnp.sqrt(var), min_std)
    learnt = count > 0
    return CEMState(jnp.where(learnt, mean, state.mean), jnp.where(learnt, std, state.std))


def reset(state: CEMState, init_std: float = 1.0) -> CEMState:
    """Back to N(0, init_std^2 I), same shape and dtype (guidance does this every P calls)."""
    _check_state(state)
    return CEMState(jnp.zeros_like(state.mean), jnp.full_like(state.std, init_std))
