"""How a strategy scores its candidate plans (higher = more worth driving).

A scorer is built once per call, `scorer(params, cfg, prep, memory, env, env_state, cost) ->
(evaluate, memory)`, where `evaluate(waypoints (N, H, 2), key) -> (N,)` and `memory` is the call's
memory with whatever the scorer itself remembers (the geometric oracle's visited positions).
A score is NaN where the prediction it rests on is not finite, +inf where the database is empty.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from vanderer_jax.guidance.blocks import (encode_frames, end_poses, geometric_novelty, imagine_final_latents,
                                          imagine_latents, path_points, score_novelty, unvisited_cells_crossed)
from vanderer_jax.nets import rnd as rnd_net


def _finite_or_nan(finals, scores):
    """A non-finite prediction makes its score NaN whatever the cost would say of it."""
    ok = jnp.all(jnp.isfinite(finals.reshape(finals.shape[0], -1)), axis=1)
    return jnp.where(ok, scores, jnp.nan)


def imagined_vcm(params, cfg, prep, memory, env=None, env_state=None, cost=None):
    """VANDERER's score: the world model imagines each plan's future views, the VCM scores the
    final one (`score_views="all"`: the mean over all imagined views) against the database."""

    def evaluate(waypoints, key):
        if cfg.guidance.score_views == "all":
            views = imagine_latents(params, cfg, prep.latents, waypoints, key)  # (N, V, h, w, c)
            n, v = views.shape[:2]
            nov = score_novelty(cfg, views.reshape(n * v, *views.shape[2:]), memory, cost).reshape(n, v)
            ok = jnp.all(jnp.isfinite(views.reshape(n, -1)), axis=1)
            return jnp.where(ok, jnp.mean(nov, axis=1), jnp.nan)
        finals = imagine_final_latents(params, cfg, prep.latents, waypoints, key)
        return _finite_or_nan(finals, score_novelty(cfg, finals, memory, cost))

    return evaluate, memory


def imagined_rnd(params, cfg, prep, memory, env=None, env_state=None, cost=None):
    """DP-RND: the Random Network Distillation error of each plan's imagined final view."""

    def evaluate(waypoints, key):
        finals = imagine_final_latents(params, cfg, prep.latents, waypoints, key)
        return _finite_or_nan(finals, rnd_net.rnd_error(params.rnd_target, memory.own.predictor, finals))

    return evaluate, memory


def rendered_vcm(params, cfg, prep, memory, env=None, env_state=None, cost=None):
    """Oracle world model (privileged): the simulator renders each plan's end pose, the VCM scores it."""

    def evaluate(waypoints, key):
        ends = end_poses(env_state.info["pose"], waypoints)
        town = env_state.info["town"]
        finals = encode_frames(params, cfg, jax.vmap(lambda p: env.render_pose(town, p))(ends))
        return _finite_or_nan(finals, score_novelty(cfg, finals, memory, cost))

    return evaluate, memory


class Visited(NamedTuple):
    """The geometric oracle's own memory: a ring buffer of the car's true positions."""

    positions: jax.Array  # (V, 2) world frame
    valid: jax.Array  # (V,) bool


def init_visited(cfg) -> Visited:
    v = cfg.guidance.visited_capacity
    return Visited(jnp.zeros((v, 2), jnp.float32), jnp.zeros((v,), bool))


def geometric(params, cfg, prep, memory, env=None, env_state=None, cost=None):
    """Oracle novelty (privileged): the distance of each plan's true end point to the nearest
    position the car has been at (the car's position is remembered at every call)."""
    slot = memory.calls % cfg.guidance.visited_capacity
    seen = memory.own
    seen = Visited(seen.positions.at[slot].set(env_state.info["pose"][:2]), seen.valid.at[slot].set(True))
    memory = memory._replace(own=seen)

    def evaluate(waypoints, key):
        ends = end_poses(env_state.info["pose"], waypoints)
        return geometric_novelty(ends[:, :2], seen.positions, seen.valid)

    return evaluate, memory


def path_cells(params, cfg, prep, memory, env=None, env_state=None, cost=None):
    """Oracle path (privileged): the not-yet-visited coverage cells each plan's path crosses."""

    def evaluate(waypoints, key):
        return unvisited_cells_crossed(env_state.info["coverage"], path_points(env_state.info["pose"], waypoints))

    return evaluate, memory


def external(score_fn):
    """`score_fn(waypoints) -> (N,)` in place of the strategy's own score (tests, external objectives)."""
    return lambda waypoints, key: jnp.asarray(score_fn(waypoints), jnp.float32)
