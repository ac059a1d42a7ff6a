"""Gradient guidance: ascend a smooth novelty w.r.t. the mean of the policy's initial noise,
through the policy, the world model and a soft VCM (the differentiable variant of VANDERER)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from vanderer_jax import cem
from vanderer_jax.guidance.blocks import (imagine_final_latents, make_proposer, prepare,
                                          soft_novelty, step_keys)
from vanderer_jax.guidance.vanderer import execute


def grad(params, cfg, frames, memory, key, **_):
    """`grad_steps` gradient steps on the noise mean (a step whose value or gradient is not finite
    is skipped); the executed noise is drawn around the new mean, as VANDERER's. The candidates
    reported in StepInfo are N draws around it (unscored)."""
    g = cfg.guidance
    keys = step_keys(key)
    n = g.num_candidates
    prep = prepare(params, cfg, frames, memory)
    memory = prep.memory
    propose = make_proposer(params, cfg, prep.c_t, keys.chain, n)

    def objective(mean, k):
        finals = imagine_final_latents(params, cfg, prep.latents, propose(mean[None]), k)
        return soft_novelty(cfg, finals, memory)[0]

    def ascend(carry, k):
        mean, _ = carry
        val, grad_ = jax.value_and_grad(objective)(mean, k)
        ok = jnp.isfinite(val) & jnp.all(jnp.isfinite(grad_))
        return (jnp.where(ok, mean + g.grad_lr * grad_, mean), ok), val

    state = memory.cem
    (mean, ok), _ = jax.lax.scan(ascend, (state.mean, jnp.array(True)), jax.random.split(keys.iterate, g.grad_steps))
    guided = ok & jnp.any(memory.valid)
    state = state._replace(mean=jnp.where(guided, mean, state.mean))
    cands = propose(cem.sample(state, keys.imagine, n))
    last = (jnp.full((n,), -jnp.inf), cands, guided, ~ok)
    return execute(cfg, propose, None, state, memory, keys, prep.frame_ok, last)
