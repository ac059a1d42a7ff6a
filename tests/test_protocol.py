"""The paper's protocol pieces: a distance budget that stops a run, runs alone (unvmapped) equal to
batched ones, runs shared between processes by claim files, and the variance gate as a real branch."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from vanderer_jax import explore, guidance, pretrained, sweep
from vanderer_jax.config import get_preset
from vanderer_jax.env import make_env

TINY = get_preset("tiny").replace(env={"town": "town02"})


@pytest.fixture(scope="module")
def setup():
    params = pretrained.random_params(TINY, jax.random.key(0))
    return params, make_env("town02", TINY.env)


def test_distance_budget_stops_the_run_and_keeps_the_calls_before_it(setup):
    params, env = setup
    key = jax.random.key(2)
    free = explore.run_episode_jit(params, TINY, env, key, 6)
    free_len = np.asarray(free[2].path_length_m)
    budget = float(free_len[2]) - 1e-3  # reached during the third call
    s, _, t = explore.run_episode_jit(params, TINY, env, key, 6, distance_m=budget)
    length, pos = np.asarray(t.path_length_m), np.asarray(t.positions)
    # the calls up to the one that crossed the budget are the free run's, bit for bit
    np.testing.assert_array_equal(pos[:3], np.asarray(free[2].positions)[:3])
    # after it the car stands still and nothing is planned or counted
    assert np.all(length[3:] == length[2]) and np.all(pos[3:] == pos[2, -1])
    assert np.all(np.asarray(t.chosen)[3:] == -1) and not np.any(np.asarray(t.guided)[3:])
    assert int(s.metrics["policy_calls"]) == 3
    assert float(s.metrics["path_length_m"]) == pytest.approx(float(free_len[2]))


def test_a_run_alone_equals_its_batched_self_and_claims_share_runs(tmp_path):
    specs = [sweep.RunSpec("random", "town02", s) for s in (0, 1)]
    kw = dict(random_init=True, progress=False, distance_m=30.0)
    batched = sweep.run_sweep(specs, TINY, str(tmp_path / "b"), 8, **kw)
    alone = sweep.run_sweep(specs, TINY, str(tmp_path / "a"), 8, runs_per_batch=1, **kw)
    for b, a in zip(batched, alone):
        assert a["distance_budget_m"] == 30.0 and a["seeds_in_group"] == 1
        # metres; the batched program's float re-association grows through DDIM over a random
        # eps-net (tests/test_explore.py), so only the first calls are compared
        np.testing.assert_allclose(a["trace"]["path_length_m"][:2], b["trace"]["path_length_m"][:2], atol=0.1)
        for r in (a, b):  # each stops at the budget: no call after the one that crossed it
            length, calls = np.asarray(r["trace"]["path_length_m"]), int(r["metrics"]["policy_calls"])
            assert calls == 8 or (length[calls - 1] >= 30.0 and length[calls - 2] < 30.0)
            assert np.all(length[calls:] == length[calls - 1])
    # another budget makes the runs stale
    out = str(tmp_path / "a")
    assert sweep.pending(specs, out, False, current=lambda s: (sweep.config_dict(
        TINY.replace(guidance={"strategy": "random"})), "random-init"), num_calls=8, distance_m=40.0) == specs
    # claims: a run claimed by another process is left to it; clear_claims frees it
    out_c = str(tmp_path / "c")
    import os
    os.makedirs(out_c)
    assert sweep._claim(out_c, specs[0])
    got = sweep.run_sweep(specs, TINY, out_c, 8, runs_per_batch=1, claim=True, **kw)
    assert [r["seed"] for r in got] == [1]
    assert sweep.clear_claims(out_c) == 2
    with pytest.raises(ValueError, match="runs_per_batch=1"):
        sweep.run_sweep(specs, TINY, out_c, 8, claim=True, **kw)
    with pytest.raises(ValueError, match="distance_m"):
        sweep.run_sweep(specs, TINY, out_c, 8, random_init=True, progress=False, distance_m=-1.0)


def test_variance_gate_is_a_branch_that_skips_scoring(setup):
    """A shut gate (threshold above any spread) leaves the scores unscored (-inf) and the
    distribution as it was; the jaxpr holds a real `cond` around the scoring."""
    params, _ = setup
    s = TINY.vae.image_size
    frames = jax.random.randint(jax.random.key(1), (TINY.policy.context_frames, s, s, 3), 0, 255).astype("uint8")
    shut = TINY.replace(guidance={"variance_threshold": 1e6})
    mem = guidance.init_memory(params, shut)
    wp, mem2, info = guidance.make_guided_step(shut)(params, frames, mem, jax.random.key(0))
    assert np.all(np.isneginf(np.asarray(info.novelty))) and not bool(info.guided)
    np.testing.assert_array_equal(np.asarray(mem2.cem.mean), np.asarray(mem.cem.mean))
    jaxpr = str(jax.make_jaxpr(lambda p, f, m, k: guidance.guided_step(p, shut, f, m, k))(params, frames, mem,
                                                                                         jax.random.key(0)))
    assert "cond[" in jaxpr
    open_ = TINY.replace(guidance={"variance_threshold": 0.0})
    _, _, info = guidance.make_guided_step(open_)(params, frames, guidance.init_memory(params, open_), jax.random.key(0))
    assert np.all(np.isfinite(np.asarray(info.novelty))) or np.all(np.isposinf(np.asarray(info.novelty)))
