"""The mechanism of guidance: a score on the candidate plans moves the EXECUTED plan.

With the shipped cpu weights at a T-junction approach in town01 (exits: straight and left), a
synthetic score that rewards the final waypoint's lateral offset to the left must make the
VANDERER step execute a left plan for >= 90 % of keys, where the unguided policy (NoMaD*) goes
left for <= 60 %. The literal DDPM sampler, whose chain noise decides the mode, must not steer
(that is the fault this test guards against: CEM refits x_T, then a fresh chain ignores it).
"""

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import get_preset, guidance, pretrained
from vanderer_jax import weights as W
from vanderer_jax.env import make_env

SHIPPED = {p[: -len(".msgpack")] for p in os.listdir(W.WEIGHTS_DIR) if p.endswith(".msgpack")}
KEYS = 32
LEFT_M = 3.0  # a plan whose final waypoint is > 3 m to the left takes the left exit


@pytest.fixture(scope="module")
def setup():
    if not {"vae", "policy"} <= SHIPPED:
        pytest.skip("needs the shipped cpu weights")
    params, cfg, _ = pretrained.load_params(get_preset("cpu"), "random", town="town01")
    env = make_env("town01", cfg.env)
    # 10 m before the end of the lane from node 0 (30, 30) to node 1 (150, 30), heading +x; the
    # context frames one policy call (4.5 m) apart behind it
    poses = jnp.array([[131.5 - 4.5 * (3 - i), 28.25, 0.0] for i in range(4)])
    frames = jax.jit(jax.vmap(lambda p: env.render_pose(0, p)))(poses)
    return params, cfg, frames


def _final_lateral(params, cfg, frames, strategy, sampler):
    cfg = cfg.replace(policy={"sampler": sampler}, guidance={"strategy": strategy})

    def score(waypoints):  # the synthetic objective: go left
        return waypoints[:, -1, 1]

    step = guidance.make_guided_step(cfg, score_fn=score)
    many = jax.jit(jax.vmap(step, in_axes=(None, None, None, 0)))
    memory = guidance.init_memory(params, cfg)
    wp, _, info = many(params, frames, memory, jax.random.split(jax.random.key(3), KEYS))
    return np.asarray(wp[:, -1, 1]), np.asarray(info.guided)


def test_the_score_moves_the_executed_plan(setup):
    params, cfg, frames = setup
    assert cfg.policy.sampler == "ddim"
    prior, _ = _final_lateral(params, cfg, frames, "random", "ddim")
    steered, guided = _final_lateral(params, cfg, frames, "vanderer", "ddim")
    p_prior, p_steered = np.mean(prior > LEFT_M), np.mean(steered > LEFT_M)
    assert 0.1 <= p_prior <= 0.6, p_prior  # a real choice: the policy goes either way
    assert guided.all()  # the variance gate let guidance act
    assert p_steered >= 0.9, (p_prior, p_steered)


def test_the_literal_ddpm_sampler_does_not_steer(setup):
    """The control: the same CEM over x_T, with the chain noise deciding the mode."""
    params, cfg, frames = setup
    prior, _ = _final_lateral(params, cfg, frames, "random", "ddpm")
    steered, _ = _final_lateral(params, cfg, frames, "vanderer", "ddpm")
    assert np.mean(steered > LEFT_M) < 0.9
    assert abs(np.mean(steered > LEFT_M) - np.mean(prior > LEFT_M)) < 0.25
