"""The baselines: the policy alone (NoMaD*, NoMaD) and best-of-N without a persistent
distribution (greedy, DP-RND, the oracle path)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import optax

from vanderer_jax import cem, policy
from vanderer_jax.guidance import scores
from typing import Any, NamedTuple

from vanderer_jax.guidance.blocks import (StepInfo, _safe_plan, base_memory, candidate_spread, context_frames_raw,
                                          frame_context, make_proposer, nomad_noise_to_waypoints, prepare,
                                          step_keys)
from vanderer_jax.nets import rnd as rnd_net


def random(params, cfg, frames, memory, key, **_):
    """NoMaD*: one sample of our diffusion policy from N(0, I), no guidance."""
    keys = step_keys(key)
    n = cfg.guidance.num_candidates
    prep = prepare(params, cfg, frames, memory)
    propose = make_proposer(params, cfg, prep.c_t, keys.chain, n)
    wp = propose(cem.sample(cem.init(2 * cfg.policy.horizon), keys.final, 1))
    safe, bad = _safe_plan(wp[0])
    info = StepInfo(novelty=jnp.full((n,), -jnp.inf), candidates=jnp.repeat(wp, n, 0),
                    chosen=jnp.zeros((), jnp.int32), executed_novelty=jnp.array(jnp.nan),
                    guided=jnp.array(False), nonfinite=bad | ~prep.frame_ok,
                    spread=jnp.zeros(()), nonfinite_frame=~prep.frame_ok)
    return safe, prep.memory._replace(calls=prep.memory.calls + 1), info


def best_of_n(params, cfg, frames, memory, key, env=None, env_state=None, score_fn=None,
              scorer=scores.imagined_vcm, learn=None):
    """N samples of the policy from N(0, I); the best-scored one is executed (the first when none
    has a finite score). No persistent distribution. `learn(params, cfg, memory) -> memory` runs
    after scoring (DP-RND trains its predictor)."""
    keys = step_keys(key)
    n = cfg.guidance.num_candidates
    prep = prepare(params, cfg, frames, memory)
    propose = make_proposer(params, cfg, prep.c_t, keys.chain, n)
    evaluate, memory = scorer(params, cfg, prep, prep.memory, env, env_state, None)
    if score_fn is not None:
        evaluate = scores.external(score_fn)
    cands = propose(cem.sample(cem.init(2 * cfg.policy.horizon), keys.iterate, n))
    s = evaluate(cands, keys.imagine)
    finite = jnp.isfinite(s)
    best = jnp.argmax(jnp.where(finite, s, -jnp.inf)).astype(jnp.int32)
    chosen = jnp.where(jnp.any(finite), best, 0)
    if learn is not None:
        memory = learn(params, cfg, memory)
    safe, bad = _safe_plan(cands[chosen])
    info = StepInfo(novelty=s, candidates=cands, chosen=chosen, executed_novelty=s[chosen],
                    guided=jnp.any(finite), nonfinite=jnp.any(jnp.isnan(s)) | bad | ~prep.frame_ok,
                    spread=candidate_spread(cands), nonfinite_frame=~prep.frame_ok)
    return safe, memory._replace(calls=memory.calls + 1), info


class RNDState(NamedTuple):
    """DP-RND's own memory: the online-trained predictor and its optimiser state."""

    predictor: Any
    opt: Any


def _rnd_optimizer(cfg):
    return optax.adam(cfg.guidance.rnd_lr)


def init_rnd_memory(params, cfg):
    """DP-RND starts from the shipped (random) predictor, which it then trains online."""
    if params.rnd_predictor_init is None or params.rnd_target is None:
        raise ValueError("strategy 'rnd' needs GuidanceParams.rnd_predictor_init and rnd_target")
    pred = params.rnd_predictor_init
    return base_memory(cfg, own=RNDState(pred, _rnd_optimizer(cfg).init(pred)))


def train_rnd(params, cfg, memory):
    """A few optax steps of the RND predictor on the valid database entries."""
    opt = _rnd_optimizer(cfg)
    w = memory.valid.astype(jnp.float32)

    def loss_fn(pred):
        err = rnd_net.rnd_error(params.rnd_target, pred, memory.database)
        return jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)

    def one(carry, _):
        pred, st = carry
        grads = jax.grad(loss_fn)(pred)
        upd, st = opt.update(grads, st, pred)
        return (optax.apply_updates(pred, upd), st), None

    (pred, st), _ = jax.lax.scan(one, tuple(memory.own), None, length=cfg.guidance.rnd_steps)
    return memory._replace(own=RNDState(pred, st))


greedy = best_of_n
rnd = functools.partial(best_of_n, scorer=scores.imagined_rnd, learn=train_rnd)
oracle_path = functools.partial(best_of_n, scorer=scores.path_cells)


def init_nomad_memory(params, cfg):
    """NoMaD's policy reads raw frames: its cache holds the (T+1, S, S, 3) uint8 context."""
    return base_memory(cfg, context=frame_context(cfg))


def nomad(params, cfg, frames, memory, key, **_):
    """NoMaD: the EfficientNet policy on raw frames; the first of `nomad_samples` samples is
    executed (if it is not finite, the first finite one, else a stop)."""
    keys = step_keys(key)
    n = cfg.guidance.nomad_samples
    frames, memory = context_frames_raw(frames, memory)
    c_t = policy.encode_context_nomad(params.nomad, cfg.nomad, frames)
    x_T = jax.random.normal(keys.final, (n, cfg.nomad.horizon, 2))
    chain = jax.random.normal(keys.chain, (cfg.nomad.num_diffusion_steps, n, cfg.nomad.horizon, 2))
    cands = nomad_noise_to_waypoints(params, cfg, c_t, x_T.reshape(n, -1), chain)
    row_ok = jnp.all(jnp.isfinite(cands.reshape(n, -1)), axis=1)
    first = jnp.argmax(row_ok).astype(jnp.int32)  # 0 when sample 0 is finite (or none is)
    wp, _ = _safe_plan(cands[first])
    info = StepInfo(novelty=jnp.full((n,), -jnp.inf), candidates=cands, chosen=first,
                    executed_novelty=jnp.array(jnp.nan), guided=jnp.array(False), nonfinite=~jnp.all(row_ok),
                    spread=candidate_spread(cands), nonfinite_frame=jnp.array(False))
    return wp, memory._replace(calls=memory.calls + 1), info
