"""The mechanism of guidance: a score on the candidate plans moves the EXECUTED plan.

With the shipped cpu weights at a T-junction approach in town01 (exits: straight and left), a
synthetic score that rewards the final waypoint's lateral offset towards the exit the unguided
policy (NoMaD*) takes less often (it takes it for 10-50 % of keys: a real choice) must make the
VANDERER step execute that exit for >= 85 % of keys, at least 40 points more than the policy
alone (measured: 0.19 -> 0.97 toward the straight exit; one CEM iteration 0.69). The literal DDPM
sampler, whose chain noise decides the mode, must not steer: it moves the share by less than 25
points (measured 0.28 -> 0.41 toward the straight exit; that is the fault this test guards against:
CEM refits x_T, then a fresh chain ignores it).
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


def _final_lateral(params, cfg, frames, strategy, sampler, toward=1.0):
    cfg = cfg.replace(policy={"sampler": sampler}, guidance={"strategy": strategy})

    def score(waypoints):  # the synthetic objective: go left (toward = 1) or right (-1)
        return toward * waypoints[:, -1, 1]

    step = guidance.make_guided_step(cfg, score_fn=score)
    many = jax.jit(jax.vmap(step, in_axes=(None, None, None, 0)))
    memory = guidance.init_memory(params, cfg)
    wp, _, info = many(params, frames, memory, jax.random.split(jax.random.key(3), KEYS))
    return np.asarray(wp[:, -1, 1]), np.asarray(info.guided)


def test_the_score_moves_the_executed_plan(setup):
    params, cfg, frames = setup
    assert cfg.policy.sampler == "ddim"
    prior, _ = _final_lateral(params, cfg, frames, "random", "ddim")
    toward, takes = _minority(prior)
    steered, guided = _final_lateral(params, cfg, frames, "vanderer", "ddim", toward)
    p_prior, p_steered = np.mean(takes(prior)), np.mean(takes(steered))
    assert 0.1 <= p_prior <= 0.5, p_prior  # a real choice: the policy goes either way
    assert guided.all()  # the variance gate let guidance act
    assert p_steered >= 0.85 and p_steered - p_prior >= 0.4, (toward, p_prior, p_steered)


def _minority(final_lateral):
    """The direction of the exit the plans take less often, and its test on final offsets."""
    if np.mean(final_lateral > LEFT_M) <= 0.5:
        return 1.0, lambda y: y > LEFT_M  # left
    return -1.0, lambda y: y <= LEFT_M  # straight on


def test_the_literal_ddpm_sampler_does_not_steer(setup):
    """The control: the same CEM over x_T, with the chain noise deciding the mode."""
    params, cfg, frames = setup
    prior, _ = _final_lateral(params, cfg, frames, "random", "ddpm")
    toward, takes = _minority(prior)
    steered, _ = _final_lateral(params, cfg, frames, "vanderer", "ddpm", toward)
    assert np.mean(takes(steered)) < 0.85
    assert abs(np.mean(takes(steered)) - np.mean(takes(prior))) < 0.25
