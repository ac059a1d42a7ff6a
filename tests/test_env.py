"""The brax town env: shapes, driving, collisions, determinism, vmap over towns, jit, wrappers."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import env as E
from vanderer_jax.env import towns

CFG = EnvConfig(image_size=32, render_k=16)
TOWN = "town02"
# one two-town env serves every test: its compiled step runs single envs in either town and,
# vmapped, envs in different towns (each test stays one compile or two, < 30 s on 2 CPU cores)
TOWNS = [TOWN, "town01"]
STRAIGHT = jnp.stack([jnp.arange(1, 9) * 5.0, jnp.zeros(8)], -1)  # 8 waypoints, 5 m apart, ahead


def _straight_lane_pose(town, s=6.0, need=60.0):
    """A pose on a straight lane with `need` metres of straight lane ahead."""
    for pl in town.lane_polylines:
        d = np.diff(pl, axis=0)
        L = np.linalg.norm(d, axis=1).sum()
        chord = np.linalg.norm(pl[-1] - pl[0])
        if L > need + s + 5 and chord > 0.999 * L:
            t = (pl[-1] - pl[0]) / chord
            p = pl[0] + s * t
            return np.array([p[0], p[1], math.atan2(t[1], t[0])], np.float32)
    raise AssertionError("no straight lane")


def _facing_building(town, gap=6.0):
    """A pose `gap` metres in front of the middle of a large building's face, facing it, clear."""
    ok = (town.box_kind == towns.KIND_BUILDING) & town.box_collidable
    for b in town.boxes[ok]:
        cx, cy, _, hx, hy, _, yaw = b
        if hx < 5:
            continue
        n = np.array([-math.sin(yaw), math.cos(yaw)])
        for side in (1.0, -1.0):
            p = np.array([cx, cy]) + side * n * (hy + gap + E.mjcf.CAR_HALF[0])
            heading = math.atan2(-side * n[1], -side * n[0])
            if not towns.car_collides(town, p[0], p[1], heading, margin=0.5):
                return np.array([p[0], p[1], heading], np.float32), b
    raise AssertionError("no free building face")


@pytest.fixture(scope="module")
def env():
    return E.VandererEnv(TOWNS, CFG)


@pytest.fixture(scope="module")
def fns(env):
    return {"reset": jax.jit(env.reset), "reset_at": jax.jit(env.reset_at), "step": jax.jit(env.step)}


@pytest.fixture(scope="module")
def wrapped(env):
    """brax's training wrappers (Vmap, Episode of 2 calls, AutoReset), jitted once."""
    from brax.envs.wrappers import training

    w = training.wrap(env, episode_length=2)
    return w, jax.jit(w.reset), jax.jit(w.step)


def test_reset_step_shapes_and_dtypes(env, fns):
    s = fns["reset"](jax.random.PRNGKey(0), 0)
    assert s.obs.keys() == {"rgb"}
    assert s.obs["rgb"].shape == (32, 32, 3) and s.obs["rgb"].dtype == jnp.uint8
    assert env.observation_size == {"rgb": (32, 32, 3)}
    assert env.action_size == 16
    s2 = fns["step"](s, STRAIGHT)
    for st in (s, s2):
        assert st.reward.shape == () and st.done.shape == () and float(st.done) == 0.0
        assert set(st.metrics) == {"area_m2", "path_length_m", "apl_m", "collisions", "policy_calls",
                                   "pf_percent", "contact_percent"}
        assert st.info["substep_contact"].shape == (CFG.substeps,)
        assert all(v.dtype == jnp.float32 and v.shape == () for v in st.metrics.values())
        assert st.info["pose"].shape == (3,)
        assert st.info["substep_xy"].shape == (CFG.substeps, 2)
        assert st.info["in_collision"].dtype == jnp.bool_
        assert st.info["town"].dtype == jnp.int32
        assert isinstance(st.info["coverage"], E.cov.CoverageState)
    assert float(s2.metrics["policy_calls"]) == 1.0
    # the start pose comes from the town's start table
    starts = np.asarray(env.tables.starts[0])
    assert np.min(np.abs(starts - np.asarray(s.info["pose"])).sum(1)) < 1e-5
    # flat (2H,) waypoints are accepted; wrong shapes are refused with a clear message
    flat = jax.eval_shape(env.step, s, STRAIGHT.reshape(-1))
    assert jax.tree.map(lambda x: x.shape, flat.info) == jax.tree.map(lambda x: x.shape, s2.info)
    with pytest.raises(ValueError, match=r"\(H, 2\)"):
        env.step(s, jnp.zeros((2, 8, 2)))


def test_straight_drive_path_and_area(env, fns):
    town = towns.get_town(TOWN)
    pose0 = _straight_lane_pose(town)
    s = fns["reset_at"](jnp.asarray(pose0), 0)
    assert not bool(s.info["in_collision"])
    path = [np.asarray(s.info["pose"][:2])[None]]
    lengths = []
    for _ in range(6):
        prev = float(s.metrics["path_length_m"])
        s = fns["step"](s, STRAIGHT)
        lengths.append(float(s.metrics["path_length_m"]) - prev)
        path.append(np.asarray(s.info["substep_xy"]))
    # after the first call (accelerating from rest) the car cruises: ~5 m/s x 1 s per call
    assert 0.5 < lengths[0] < CFG.cruise_speed
    np.testing.assert_allclose(lengths[2:], CFG.cruise_speed * CFG.substeps * CFG.sim_dt, atol=0.25)
    assert int(s.metrics["collisions"]) == 0 and float(s.metrics["pf_percent"]) == 0.0
    pts = np.concatenate(path)
    # the path length is the sum of the per-substep steps; it stays on the lane
    np.testing.assert_allclose(float(s.metrics["path_length_m"]),
                               np.linalg.norm(np.diff(pts, axis=0), axis=1).sum(), rtol=1e-4)
    heading = np.array([math.cos(pose0[2]), math.sin(pose0[2])])
    lateral = (pts - pose0[:2]) @ np.array([-heading[1], heading[0]])
    assert np.abs(lateral).max() < 0.05
    # area = 16 m^2 x unique cells of the path (numpy reference, fine sampling)
    fine = np.concatenate([a + np.linspace(0, 1, 20)[:, None] * (b - a)
                           for a, b in zip(pts[:-1], pts[1:])])
    cells = {tuple(c) for c in np.floor(fine / CFG.cell_size).astype(int)}
    assert float(s.metrics["area_m2"]) == 16.0 * len(cells)
    np.testing.assert_allclose(float(s.metrics["apl_m"]),
                               16.0 * len(cells) / float(s.metrics["path_length_m"]), rtol=1e-5)


def test_collision_with_building(env, fns):
    town = towns.get_town(TOWN)
    pose0, box = _facing_building(town)
    s = fns["reset_at"](jnp.asarray(pose0), 0)
    assert not bool(s.info["in_collision"])
    onsets, hits, gaps = [], [], []
    tab = env._table(0)
    gap_fn = jax.jit(lambda p: jnp.min(jnp.where(tab.box_valid, E._rect_gaps(p, env._car_half, tab.boxes),
                                                 jnp.inf)))
    contact = []
    for _ in range(5):
        s = fns["step"](s, STRAIGHT)
        onsets.append(int(s.info["collision_onsets"]))
        hits.append(bool(s.info["in_collision"]))
        gaps.append(float(gap_fn(s.info["pose"])))
        assert bool(env.in_collision(s)) == hits[-1]
        # the per-step contact flags are the footprint test at each step's pose
        want = [float(gap_fn(p)) < 0 for p in np.asarray(s.info["substep_pose"])]
        assert np.asarray(s.info["substep_contact"]).tolist() == want
        contact.append(sum(want))
    # it drives into the wall once and then keeps pushing: one onset, in collision to the end
    assert sum(onsets) == 1 and hits[-1]
    assert int(s.metrics["collisions"]) == 1
    assert float(s.metrics["pf_percent"]) == pytest.approx(100.0 / 5)
    # PF counts the contact once; the contact share counts every step of it
    assert contact[-1] == CFG.substeps and sum(contact) > 2 * CFG.substeps
    assert float(s.metrics["contact_percent"]) == pytest.approx(100.0 * sum(contact) / (5 * CFG.substeps))
    # MJX contacts stop the car at the facade: penetration of a few centimetres at most
    assert min(gaps) > -0.1
    d_face = box[4] + E.mjcf.CAR_HALF[0]  # centre-to-face distance when touching
    dist = np.linalg.norm(np.asarray(s.info["pose"][:2]) - box[:2])
    assert dist > d_face - 0.1


def test_non_finite_waypoints_stop_the_car(env, fns):
    s = fns["step"](fns["reset"](jax.random.PRNGKey(5), 0), STRAIGHT)
    assert not bool(s.info["bad_action"])
    bad = STRAIGHT.at[3, 1].set(jnp.nan)
    p0 = np.asarray(s.info["pose"])
    s = fns["step"](s, STRAIGHT.at[0, 0].set(jnp.nan))
    assert bool(s.info["bad_action"])
    s = fns["step"](s, bad)  # only the executed waypoints matter: index 3 is not tracked
    assert not bool(s.info["bad_action"])
    s = fns["step"](fns["step"](s, jnp.full_like(STRAIGHT, jnp.inf)), jnp.full_like(STRAIGHT, jnp.nan))
    assert bool(s.info["bad_action"]) and np.all(np.isfinite(np.asarray(s.info["pose"])))
    assert float(jnp.linalg.norm(s.pipeline_state.data.qvel[:2])) < 0.05  # braked to a stop
    assert np.linalg.norm(np.asarray(s.info["pose"][:2]) - p0[:2]) < 20.0


def test_same_key_same_trajectory(env, fns):
    def run(key):
        s = fns["reset"](key, 0)
        out = [s.info["pose"]]
        for i in range(3):
            wp = STRAIGHT.at[:, 1].set(2.0 * i)
            s = fns["step"](s, wp)
            out.append(s.info["pose"])
        return np.stack(out), np.asarray(s.obs["rgb"]), s.info["coverage"].visited

    a, b = run(jax.random.PRNGKey(3)), run(jax.random.PRNGKey(3))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    np.testing.assert_array_equal(a[2], b[2])
    c = run(jax.random.PRNGKey(4))
    assert not np.array_equal(a[0][0], c[0][0])  # another key, another start


def _keys_for_towns(n_towns, want):
    """Keys whose reset() draws the towns `want` (reset picks the town from the key)."""
    out, i = [], 0
    for t in want:
        while True:
            k = jax.random.PRNGKey(100 + i)
            i += 1
            if int(jax.random.randint(jax.random.split(k)[0], (), 0, n_towns)) == t:
                out.append(k)
                break
    return jnp.stack(out)


def test_vmap_over_two_towns_equals_single_runs(env, fns, wrapped):
    # brax's VmapWrapper vmaps reset/step over envs; here two envs in two different towns
    _, reset_b, step_b = wrapped
    keys = _keys_for_towns(2, [0, 1])
    wps = jnp.stack([STRAIGHT, STRAIGHT.at[:, 1].set(1.0)])
    vm = step_b(reset_b(keys), wps)
    for i in range(2):
        one = fns["step"](fns["reset"](keys[i], i), wps[i])
        np.testing.assert_allclose(vm.info["pose"][i], one.info["pose"], atol=1e-4)
        np.testing.assert_array_equal(vm.obs["rgb"][i], one.obs["rgb"])
        np.testing.assert_array_equal(vm.info["coverage"].visited[i], one.info["coverage"].visited)
        assert float(vm.metrics["area_m2"][i]) == float(one.metrics["area_m2"])
        assert int(vm.info["town"][i]) == int(one.info["town"]) == i
    # the envs really are in different towns: different start tables, different views
    assert not np.allclose(vm.info["pose"][0], vm.info["pose"][1])
    assert not np.array_equal(vm.obs["rgb"][0], vm.obs["rgb"][1])


def test_jit_compiles_once(env, fns):
    s = fns["reset"](jax.random.PRNGKey(0), 0)
    s = fns["step"](s, STRAIGHT)
    n = fns["step"]._cache_size()
    for i in range(4):  # new waypoints, new states, other town: no retrace, no recompile
        s = fns["step"](s, STRAIGHT * (1.0 + 0.1 * i))
    s = fns["step"](fns["reset_at"](env.tables.starts[1, 0], 1), STRAIGHT)
    assert fns["step"]._cache_size() == n == 1
    assert int(s.info["town"]) == 1


def test_brax_wrappers_episode_and_auto_reset(env, wrapped):
    w, reset_b, step_b = wrapped
    assert w.observation_size == {"rgb": (32, 32, 3)}
    s = reset_b(jax.random.split(jax.random.PRNGKey(0), 2))
    assert s.obs["rgb"].shape == (2, 32, 32, 3)
    first = np.asarray(s.info["pose"])
    a = jnp.broadcast_to(STRAIGHT, (2,) + STRAIGHT.shape)
    s = step_b(s, a)
    assert np.all(np.asarray(s.done) == 0)
    assert not np.allclose(np.asarray(s.pipeline_state.data.qpos[:, :3]), first)
    s = step_b(s, a)
    assert np.all(np.asarray(s.done) == 1)
    # auto-reset: the core state went back to the first state of the episode
    np.testing.assert_allclose(np.asarray(s.pipeline_state.data.qpos[:, :3]), first, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(s.obs["rgb"]), np.asarray(s.info["first_obs"]["rgb"]))
    s = step_b(s, a)  # the next call starts from the reset state: one call's worth of metrics
    assert np.all(np.asarray(s.metrics["policy_calls"]) == 1.0)
    assert np.all(np.asarray(s.info["steps"]) == 1)
