"""VANDERER and the strategies that are VANDERER with one part swapped.

VANDERER (the paper's Fig. 3) keeps a Gaussian over the diffusion policy's initial noise across
calls and, at every call, refits it towards the noises whose imagined futures look most novel:

  context -> N noises -> denoise -> imagine -> score -> top-r refit (L iterations, variance gate)
  -> sample the executed noise -> execute -> reset the distribution every P calls.

Its variants swap one part: the proposal (`no_dp`: Gaussian actions instead of the policy;
`vanderer_nomad`: NoMaD's policy; both declared in `strategies.py`), the cost (`no_frm`:
index-aligned L2 instead of reciprocal matching) or the score (the oracles `oracle_wm`, rendered
futures, and `oracle_novelty`, true geometric novelty).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from vanderer_jax import cem
from vanderer_jax.guidance import scores
from vanderer_jax.guidance.blocks import (StepInfo, _safe_plan, base_memory, candidate_spread, executed_chain,
                                          frame_context, latent_context, make_proposer, prepare, step_keys)


def vanderer(params, cfg, frames, memory, key, env=None, env_state=None, score_fn=None,
             scorer=scores.imagined_vcm, cost=None):
    """One VANDERER call: (waypoints (H, 2), memory, StepInfo)."""
    keys = step_keys(key)
    n = cfg.guidance.num_candidates
    prep = prepare(params, cfg, frames, memory)  # context: encode, cache, insert the current view
    propose = make_proposer(params, cfg, prep.c_t, keys.chain, n)  # noise -> the policy's plan
    evaluate, memory = scorer(params, cfg, prep, prep.memory, env, env_state, cost)  # imagine + VCM
    if score_fn is not None:
        evaluate = scores.external(score_fn)
    state, last = cem_search(cfg, propose, evaluate, memory.cem, keys.iterate, n)  # L refits
    return execute(cfg, propose, evaluate, state, memory, keys, prep.frame_ok, last)


def cem_search(cfg, propose, evaluate, state: cem.CEMState, key, n: int):
    """L CEM iterations over the noise: sample N, plan, score, refit to the top r. The variance
    gate (the paper: guidance only when the candidates differ enough) is a real branch: a run
    that is not vmapped skips the world model and the matching when the gate is shut (under vmap
    lax.cond runs both branches and selects). Returns (state, the last iteration's (scores,
    candidates), whether any iteration refitted, whether any score was NaN)."""
    g = cfg.guidance

    def one(st, k):
        k_s, k_e = jax.random.split(k)
        flat = cem.sample(st, k_s, n)
        cands = propose(flat)
        spread_ok = candidate_spread(cands) >= g.variance_threshold
        s = jax.lax.cond(spread_ok, lambda: evaluate(cands, k_e), lambda: jnp.full((n,), -jnp.inf, jnp.float32))
        nonfinite = jnp.any(jnp.isnan(s))
        known = jnp.any(jnp.isfinite(s))  # +inf everywhere = empty database
        guided = known & ~nonfinite & spread_ok
        upd = cem.update(st, flat, s, g.top_r, g.min_std)
        st = jax.tree.map(lambda a, b: jnp.where(guided, a, b), upd, st)
        return st, (s, cands, guided, nonfinite)

    state, hist = jax.lax.scan(one, state, jax.random.split(key, g.cem_iters))
    return state, (hist[0][-1], hist[1][-1], jnp.any(hist[2]), jnp.any(hist[3]))


def execute(cfg, propose, evaluate, state: cem.CEMState, memory, keys, frame_ok, last):
    """Sample the executed noise from the (refitted) distribution and plan it; reset the
    distribution every `reset_period` calls. The executed noise goes through the candidates' map:
    under DDIM that is x_T -> plan, so the refitted distribution decides the plan. The literal
    DDPM sampler gives it a fresh chain. `evaluate=None`: the executed plan is not scored."""
    g = cfg.guidance
    s, cands, guided, nonfinite = last
    wp = propose(cem.sample(state, keys.final, 1), executed_chain(cfg, keys.final_chain))
    executed_novelty = jnp.array(jnp.nan)
    if g.score_executed and evaluate is not None:
        executed_novelty = evaluate(wp, jax.random.fold_in(keys.imagine, 1))[0]
    calls = memory.calls + 1
    reset = (calls % g.reset_period) == 0
    state = jax.tree.map(lambda a, b: jnp.where(reset, a, b), cem.reset(state), state)
    safe, bad = _safe_plan(wp[0])
    info = StepInfo(novelty=s, candidates=cands, chosen=jnp.array(-1, jnp.int32),
                    executed_novelty=executed_novelty, guided=guided,
                    nonfinite=nonfinite | bad | ~frame_ok, spread=candidate_spread(cands),
                    nonfinite_frame=~frame_ok)
    return safe, memory._replace(cem=state, calls=calls), info


# the variants: the proposal comes from the registry (strategies.Strategy.proposal)
no_dp = vanderer
vanderer_nomad = vanderer
no_frm = functools.partial(vanderer, cost="aligned_l2")
oracle_wm = functools.partial(vanderer, scorer=scores.rendered_vcm)
oracle_novelty = functools.partial(vanderer, scorer=scores.geometric)


def init_nomad_pair_memory(params, cfg):
    """vanderer_nomad: NoMaD's policy reads raw frames, the world model and the VCM latents."""
    return base_memory(cfg, context=(frame_context(cfg), latent_context(cfg)))


def init_visited_memory(params, cfg):
    """oracle_novelty remembers the car's true positions."""
    return base_memory(cfg, own=scores.init_visited(cfg))
