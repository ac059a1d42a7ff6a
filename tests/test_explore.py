"""Exploration drivers and the `vanderer explore` CLI, on the tiny preset with random nets."""

import json
import logging
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import explore, guidance, pretrained
from vanderer_jax.cli import main as cli_main
from vanderer_jax.config import get_preset
from vanderer_jax.env import make_env

TINY = get_preset("tiny").replace(guidance={"variance_threshold": 0.0}, env={"town": "town02"})
CALLS = 3


@pytest.fixture(scope="module")
def setup():
    params = pretrained.random_params(TINY, jax.random.key(0))
    env = make_env("town02", TINY.env)
    return params, env


def test_scan_driver_matches_python_driver_and_is_deterministic(setup, caplog):
    params, env = setup
    key = jax.random.key(5)
    s1, _, t1 = explore.run_episode_jit(params, TINY, env, key, CALLS)
    s2, _, t2 = explore.run_episode_jit(params, TINY, env, key, CALLS)
    np.testing.assert_array_equal(np.asarray(t1.positions), np.asarray(t2.positions))  # bit-identical
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        s3, t3, timing, _ = explore.explore(params, TINY, env, key, CALLS, progress=False)
    # the Python driver compiles its guided step once: no recompile across calls
    compiles = [r for r in caplog.records if "Compiling jit(guided_step)" in r.getMessage()]
    assert len(compiles) == 1, [r.getMessage()[:120] for r in compiles]
    np.testing.assert_allclose(np.asarray(t3.positions), np.asarray(t1.positions), atol=1e-3)
    assert t1.positions.shape == (CALLS, TINY.env.substeps, 2)
    assert t1.candidates.shape == (CALLS, TINY.guidance.num_candidates, TINY.policy.horizon, 2)
    m = explore.summarize(s1, t1)
    assert m["policy_calls"] == CALLS
    assert m["path_length_m"] > 0 and m["area_m2"] > 0
    assert timing["policy_call_s_median"] > 0


def test_vmap_over_seeds_equals_single_runs(setup):
    params, env = setup
    keys = jax.random.split(jax.random.key(1), 2)
    fn = jax.jit(jax.vmap(lambda k: explore.run_episode(params, TINY, env, k, 2)[2].positions))
    batched = np.asarray(fn(keys))
    for i in range(2):
        single = np.asarray(explore.run_episode_jit(params, TINY, env, keys[i], 2)[2].positions)
        # metres; DDIM over a random eps-net amplifies the batched program's float re-association
        # (x0 = (x - s1 eps) / s0 with 1 / s0 ~ 204 at its first step) to a few cm in 2 calls
        np.testing.assert_allclose(batched[i], single, atol=0.1)


@pytest.mark.parametrize("strategy", ["oracle_wm", "oracle_novelty", "oracle_path"])
def test_oracle_strategies_run(setup, strategy):
    params, env = setup
    cfg = TINY.replace(guidance={"strategy": strategy})
    _, memory, trace = explore.run_episode_jit(params, cfg, env, jax.random.key(0), 2)
    assert np.all(np.isfinite(np.asarray(trace.waypoints)))
    assert bool(np.asarray(trace.guided).any())  # the oracle knows the visited places from call 0
    with pytest.raises(ValueError, match="privileged"):
        guidance.guided_step(params, cfg, None, memory, jax.random.key(0))


def test_geometric_novelty_and_end_poses():
    wp = np.array([[[1.0, 0.0], [2.0, 0.0]], [[0.0, 1.0], [0.0, 2.0]]], np.float32)
    ends = np.asarray(guidance.end_poses(np.array([10.0, 5.0, np.pi / 2], np.float32), wp))
    np.testing.assert_allclose(ends[0], [10.0, 7.0, np.pi / 2], atol=1e-5)  # forward = +y
    np.testing.assert_allclose(ends[1], [8.0, 5.0, np.pi], atol=1e-5)  # left = -x
    visited = np.array([[10.0, 7.0], [0.0, 0.0]], np.float32)
    d = np.asarray(guidance.geometric_novelty(ends[:, :2], visited, np.array([True, False])))
    np.testing.assert_allclose(d, [0.0, np.hypot(2.0, 2.0)], atol=1e-5)
    d = np.asarray(guidance.geometric_novelty(ends[:, :2], visited, np.array([False, False])))
    assert np.all(np.isinf(d))


def test_cli_explore_writes_a_run_and_refuses_to_overwrite(tmp_path, capsys):
    out = str(tmp_path / "run")
    args = ["explore", "--town", "town02", "--method", "random", "--calls", "2", "--preset", "tiny",
            "--random-init", "--out", out, "--no-progress"]
    assert cli_main(args) == 0
    m = json.load(open(os.path.join(out, "metrics.json")))
    for k in ("area_m2", "path_length_m", "apl_m", "pf_percent", "policy_calls", "policy_call_s_median"):
        assert k in m
    assert m["policy_calls"] == 2
    traj = np.load(os.path.join(out, "trajectory.npz"))
    assert traj["positions"].shape == (1 + 2 * TINY.env.substeps, 2)
    dec = np.load(os.path.join(out, "decisions.npz"))  # per call: what was proposed, what ran
    n, h = TINY.guidance.num_candidates, TINY.policy.horizon
    assert dec["cand_end"].shape == (2, n, 2) and dec["executed"].shape == (2, h, 2)
    assert dec["scores"].shape == (2, n) and dec["guided"].shape == (2,) and dec["poses"].shape == (2, 3)
    assert os.path.getsize(os.path.join(out, "map.png")) > 1000
    assert cli_main(args) == 2  # the folder holds a run
    assert "overwrite" in capsys.readouterr().err


@pytest.mark.parametrize("bad,msg", [(["--town", "town09"], "unknown town"),
                                     (["--method", "magic"], "unknown method")])
def test_cli_explore_bad_input(tmp_path, capsys, bad, msg):
    args = ["explore", "--preset", "tiny", "--random-init", "--out", str(tmp_path / "x"), *bad]
    assert cli_main(args) == 2
    assert msg in capsys.readouterr().err


def test_cli_explore_missing_weights_names_the_file(tmp_path, capsys):
    args = ["explore", "--preset", "tiny", "--weights", str(tmp_path / "nothing"), "--out",
            str(tmp_path / "y"), "--calls", "1"]
    assert cli_main(args) == 2
    err = capsys.readouterr().err
    assert "nothing" in err and "vae.msgpack" in err


def test_unvisited_cells_crossed_matches_a_dense_numpy_count():
    """The path oracle's score: distinct not-yet-visited 4 m cells under the path from the car
    through its waypoints, against a numpy count over a 1 cm sampling of the same polyline."""
    from vanderer_jax.env import coverage as cov

    rng = np.random.default_rng(0)
    c = cov.init_coverage(np.zeros(2, np.float32), (25, 25), (25, 25), 4.0)
    visited = rng.random((25, 25)) < 0.4
    c = c._replace(visited=jnp.asarray(visited))
    pose = np.array([50.0, 50.0, 0.7], np.float32)
    wp = np.cumsum(rng.uniform([1, -3], [7, 3], size=(5, 8, 2)), axis=1).astype(np.float32)
    got = np.asarray(guidance.unvisited_cells_crossed(c, guidance.path_points(pose, wp)))
    cs, sn = np.cos(pose[2]), np.sin(pose[2])
    for i in range(5):
        pts = np.concatenate([[[0.0, 0.0]], wp[i]])
        dense = np.concatenate([a + np.linspace(0, 1, 2000)[:, None] * (b - a) for a, b in zip(pts[:-1], pts[1:])])
        world = np.stack([pose[0] + cs * dense[:, 0] - sn * dense[:, 1], pose[1] + sn * dense[:, 0] + cs * dense[:, 1]], -1)
        cells = {(int(y // 4), int(x // 4)) for x, y in world if 0 <= x < 100 and 0 <= y < 100}
        want = sum(1 for (iy, ix) in cells if not visited[iy, ix])
        assert abs(got[i] - want) <= 1, (i, got[i], want)  # a corner clipped between samples at most


def test_explorer_loop_compiles_once_whatever_key_the_caller_passes(setup):
    """The README's library loop: reset, then 5 steps with keys made in different ways (a fresh
    `jax.random.key`, a split, numpy key data): one compiled step program, and the trajectory equals
    the scan driver's for the same keys."""
    params, env = setup
    explorer = explore.Explorer(params, TINY, env)
    state = explorer.reset(jax.random.key(3))
    keys = list(jax.random.split(jax.random.key(4), 3)) + [jax.random.key(9), np.asarray(jax.random.key_data(jax.random.key(8)))]
    poses = []
    for k in keys:
        state, info = explorer.step(state, k)
        poses.append(np.asarray(state.env_state.info["pose"]))
        assert info.waypoints.shape == (TINY.policy.horizon, 2)
    assert explorer.compiles() == 1
    m = explorer.metrics(state)
    assert m["policy_calls"] == 5 and m["path_length_m"] > 0 and isinstance(m["collisions"], int)
    # the same keys through the separately jitted guided step and env step give the same run
    # (to float re-association, which DDIM over a random eps-net amplifies to cm)
    step_policy, step_env = guidance.make_guided_step(TINY), jax.jit(env.step)
    ref_state = jax.jit(env.reset)(jax.random.key(3))
    memory = guidance.init_memory(params, TINY)
    for k, pose in zip(keys, poses):
        k = k if not isinstance(k, np.ndarray) else jax.random.wrap_key_data(jnp.asarray(k))
        wp, memory, _ = step_policy(params, ref_state.obs["rgb"], memory, k)
        ref_state = step_env(ref_state, wp)
        np.testing.assert_allclose(np.asarray(ref_state.info["pose"]), pose, atol=0.1)
    with pytest.raises(ValueError, match="key must be"):
        explorer.step(state, np.zeros(3, np.float32))
