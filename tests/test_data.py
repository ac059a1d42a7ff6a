"""Expert data: route planner, expert driver, dataset format, samplers, resumable collection."""

from __future__ import annotations

import dataclasses
import json
import os
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from vanderer_jax.config import EnvConfig, get_preset
from vanderer_jax.data import collect as col
from vanderer_jax.data import dataset as ds
from vanderer_jax.data import expert, planner
from vanderer_jax.env import controller as ctl
from vanderer_jax.env import towns

# ----------------------------------------------------------------------------- planner


def grid_graph(n=5, step=100.0):
    nodes = np.array([(i * step, j * step) for j in range(n) for i in range(n)], float)
    edges = []
    for j in range(n):
        for i in range(n):
            k = j * n + i
            if i + 1 < n:
                edges.append((k, k + 1))
            if j + 1 < n:
                edges.append((k, k + n))
    return planner.RoadGraph.undirected(nodes, np.array(edges))


def test_shortest_path_on_grid_is_manhattan():
    g = grid_graph()
    path, length = planner.shortest_path(g, 0, 24)
    assert length == pytest.approx(800.0)
    assert path[0] == 0 and path[-1] == 24 and len(path) == 9
    assert planner.path_length(g, path) == pytest.approx(length)


def test_random_routes_have_the_asked_length_and_no_u_turns():
    g = grid_graph()
    rng = np.random.default_rng(0)
    for _ in range(50):
        path, length = planner.random_route(g, rng, (0, 1), 60.0, 300.0)
        assert path[:2] == [0, 1]
        assert 60.0 <= length <= 300.0
        assert planner.path_length(g, path[1:]) == pytest.approx(length)
        for a, b, c in zip(path[:-2], path[1:-1], path[2:]):
            assert a != c, f"U-turn at node {b}: {path}"


def test_directed_graph_respects_one_way_roads():
    nodes = np.array([[0, 0], [100, 0], [100, 100], [0, 100]], float)
    g = planner.RoadGraph(nodes, np.array([[0, 1], [1, 2], [2, 3], [3, 0]]), np.full(4, 100.0))  # a one-way loop
    path, length = planner.shortest_path(g, 1, 0)
    assert path == [1, 2, 3, 0] and length == pytest.approx(300.0)
    long = planner.chain_routes(g, np.random.default_rng(1), (0, 1), 1000.0, 60, 300)
    for a, b in zip(long[:-1], long[1:]):
        assert g.has_arc(a, b)
    assert planner.path_length(g, long) >= 1000.0


@pytest.mark.parametrize("name", towns.TOWN_NAMES)
def test_town_routes_follow_lanes(name):
    town = towns.get_town(name)
    g = planner.RoadGraph.from_town(town)
    rng = np.random.default_rng(3)
    pose = town.start_poses(5, 1)[0]
    u, v = planner.nearest_directed_edge(g, pose[:2], pose[2])
    path = planner.chain_routes(g, rng, (u, v), 800.0)
    for a, b in zip(path[:-1], path[1:]):
        assert town.lanes_between(a, b), f"{name}: no lane {a}->{b}"
    poly = expert.plan_route(town, g, pose, 600.0, np.random.default_rng(4), expert.ExpertConfig())
    assert np.linalg.norm(poly[0] - pose[:2]) < 4.0  # starts at the car (a lane width at most)
    assert planner.polyline_length(poly) >= 600.0 - 1.0
    steps = np.linalg.norm(np.diff(poly, axis=0), axis=-1)
    assert np.all(steps <= 0.5 + 1e-3)


def test_resample_polyline_spacing():
    poly = np.array([[0, 0], [10, 0], [10, 10]], float)
    r = planner.resample_polyline(poly, 0.5)
    assert r.shape == (41, 2)
    np.testing.assert_allclose(np.linalg.norm(np.diff(r, axis=0), axis=-1)[:19], 0.5, atol=1e-9)


# ----------------------------------------------------------------------------- expert with a kinematic stand-in env


@struct.dataclass
class _S:
    obs: dict
    info: dict


class KinematicEnv:
    """Stand-in for VandererEnv with the same protocol: the env's PID controller on an ideal
    unicycle, the exact footprint test against the town's boxes, frames = a colour per town."""

    def __init__(self, names, cfg: EnvConfig):
        self.cfg = cfg
        self.town_names = tuple(names)
        self.num_towns = len(names)
        self.p = ctl.params_from_config(cfg)
        from vanderer_jax.env.env import footprint_overlap  # noqa: F401 (exact test, if present)

    def reset_at(self, pose, town_index=0):
        s = self.cfg.image_size
        rgb = jnp.broadcast_to((40 * (jnp.asarray(town_index) + 1)).astype(jnp.uint8), (s, s, 3))
        return _S({"rgb": rgb}, {"pose": jnp.asarray(pose, jnp.float32), "in_collision": jnp.zeros((), bool),
                                 "pid": ctl.init_pid_state(), "speed": jnp.zeros(())})

    def step(self, st, wp):
        pose0 = st.info["pose"]
        w = ctl.robot_to_world(pose0, wp[: self.cfg.exec_waypoints])

        def sub(c, _):
            pose, pid, speed = c
            cmd, pid = ctl.pid_control(self.p, pid, pose, speed, w, self.cfg.sim_dt)
            return (ctl.unicycle_step(pose, cmd, self.cfg.sim_dt), pid, pid.v_cmd), None

        (pose, pid, speed), _ = jax.lax.scan(sub, (pose0, ctl.begin_call(st.info["pid"]), st.info["speed"]),
                                             None, length=self.cfg.substeps)
        info = dict(st.info, pose=pose, pid=pid, speed=speed)
        return _S(st.obs, info)


def _footprint_collides(town, poses):
    return [towns.car_collides(town, *p, margin=0.0) for p in poses]


def test_expert_follows_lanes_with_the_kinematic_env():
    cfg = EnvConfig(image_size=8)
    names = ["town01", "town02"]
    env = KinematicEnv(names, cfg)
    tw = [towns.get_town(n) for n in names]
    poses = np.concatenate([expert.start_poses(tw[0], 11, 2), expert.start_poses(tw[1], 12, 2)])
    tix = np.array([0, 0, 1, 1])
    ec = expert.ExpertConfig()
    rgb, pose, alive, routes = expert.drive_batch(env, tw, tix, poses, 20, ec, np.random.default_rng(0),
                                                  chunk_calls=10)
    assert rgb.shape == (20, 4, 8, 8, 3) and pose.shape == (20, 4, 3)
    assert alive.all()
    step_len = np.linalg.norm(np.diff(pose[:, :, :2], axis=0), axis=-1)
    assert np.median(step_len) == pytest.approx(cfg.cruise_speed * cfg.sim_dt * cfg.substeps, rel=0.1)
    for b in range(4):
        pts = np.asarray(routes.points[b][: int(routes.length[b])])
        dev = np.min(np.linalg.norm(pts[None] - pose[:, b, None, :2], axis=-1), axis=1)
        assert dev.max() < 1.0
        assert not any(_footprint_collides(tw[tix[b]], pose[:, b]))


def test_lateral_noise_is_a_clipped_ou_process_starting_on_the_centre():
    ec = expert.ExpertConfig(lateral_noise_m=0.4, lateral_noise_length_m=20.0, lateral_noise_max_m=10.0)
    x = expert.lateral_noise(400_000, ec, np.random.default_rng(0))
    assert x[0] == 0.0
    assert np.std(x) == pytest.approx(0.4, rel=0.05)
    lag = int(20.0 / ec.resolution)  # one correlation length: autocorrelation e^-1
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(np.exp(-1.0), abs=0.03)
    clipped = expert.lateral_noise(10_000, dataclasses.replace(ec, lateral_noise_max_m=0.3), np.random.default_rng(0))
    assert np.abs(clipped).max() == pytest.approx(0.3)
    # a straight route along +x shifted by +1 (right of travel) lies on y = -1
    line = np.stack([np.linspace(0, 10, 21), np.zeros(21)], 1)
    np.testing.assert_allclose(expert.shift_sideways(line, np.ones(21)), line + [0.0, -1.0], atol=1e-12)


def test_lateral_noise_fades_to_the_lane_centre_at_nodes():
    """With `lateral_noise_fade_m` the noisy route meets the clean one inside every node's disc
    (radius + 2 m) and leaves it only on the open road; without it, it is off there too."""
    town = towns.get_town("town03")
    g = planner.RoadGraph.from_town(town)
    pose = town.start_poses(5, 1)[0]
    nodes, radius = np.asarray(town.nodes), np.asarray(town.node_radius)
    noisy = expert.ExpertConfig(lateral_noise_m=0.4, lateral_noise_length_m=15.0)
    faded = dataclasses.replace(noisy, lateral_noise_fade_m=10.0)
    clean = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), expert.ExpertConfig())
    clean = planner.resample_polyline(clean, 0.05)  # nearest vertex ~ nearest point
    dev = {}
    for name, ec in (("noisy", noisy), ("faded", faded)):
        poly = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), ec)
        gap = (np.linalg.norm(poly[:, None] - nodes[None], axis=-1) - radius[None] - 2.0).min(axis=1)
        off = np.min(np.linalg.norm(poly[:, None] - clean[None], axis=-1), axis=1)
        dev[name] = (off[gap < 0], off[gap > 10.0])
    assert len(dev["faded"][0]) > 50 and len(dev["faded"][1]) > 200  # the route crosses discs
    assert dev["faded"][0].max() < 0.05  # on the clean route in every disc
    assert np.median(dev["faded"][1]) > 0.1  # still noisy on the open road
    assert dev["noisy"][0].max() > 0.2  # the test sees the noise in discs when it is there
    assert expert.node_fade(np.array([[0.0, 0.0], [0.0, 7.0], [0.0, 20.0]]), [[0.0, 0.0]], [3.0], 10.0) \
        == pytest.approx([0.0, 0.2, 1.0])
    with pytest.raises(ValueError, match="lateral_noise_fade_m"):
        expert.ExpertConfig(lateral_noise_fade_m=-1.0)


def test_arc_tangent_scale_changes_the_expert_route_only_in_junctions():
    """`ExpertConfig.arc_tangent_scale` reshapes the expert's turns inside the node discs and
    leaves its lanes as they were: the same route, wider arcs."""
    town = towns.get_town("town03")
    g = planner.RoadGraph.from_town(town)
    pose = town.start_poses(5, 1)[0]
    nodes, radius = np.asarray(town.nodes), np.asarray(town.node_radius)
    base = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), expert.ExpertConfig())
    wide = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), expert.ExpertConfig(arc_tangent_scale=1.5))
    dense = planner.resample_polyline(base, 0.05)
    gap = (np.linalg.norm(wide[:, None] - nodes[None], axis=-1) - radius[None]).min(axis=1)
    off = np.min(np.linalg.norm(wide[:, None] - dense[None], axis=-1), axis=1)
    assert off[gap > 2.0].max() < 0.05  # on the same lanes outside the junctions
    assert off[gap < 0].max() > 0.1  # another arc inside them
    with pytest.raises(ValueError, match="arc_tangent_scale"):
        expert.ExpertConfig(arc_tangent_scale=0.0)


def test_noise_injected_expert_drives_off_the_centre_and_back():
    """The clean expert sits on the lane centres; with lateral noise the car holds off-centre
    offsets of about the noise's size, stays within its bound (+ tracking slack) and collides
    nowhere."""
    cfg = EnvConfig(image_size=8)
    env = KinematicEnv(["town03"], cfg)
    town = towns.get_town("town03")
    lanes = np.concatenate([towns._resample(np.asarray(p, np.float64), 0.25) for p in town.lane_polylines])
    nodes = np.asarray(town.node_radius)
    poses = expert.start_poses(town, 5, 4)
    offsets = {}
    for sigma in (0.0, 0.4):
        ec = expert.ExpertConfig(lateral_noise_m=sigma, lateral_noise_length_m=15.0)
        _, pose, alive, _ = expert.drive_batch(env, [town], np.zeros(4, np.int32), poses, 40, ec,
                                               np.random.default_rng(1), chunk_calls=20)
        assert alive.all()
        xy = pose[5:, :, :2].reshape(-1, 2)
        open_road = np.all(np.linalg.norm(xy[:, None] - np.asarray(town.nodes)[None], axis=-1) > nodes + 2.0, axis=1)
        offsets[sigma] = np.min(np.linalg.norm(xy[open_road][:, None] - lanes[None], axis=-1), axis=1)
        assert not any(_footprint_collides(town, pose.reshape(-1, 3)))
    assert np.median(offsets[0.0]) < 0.05
    assert np.median(offsets[0.4]) > 0.12 and offsets[0.4].max() < ec.lateral_noise_max_m + 0.3


def test_good_prefix_and_cut_drives():
    alive = np.ones((30, 3), bool)
    alive[20:, 1] = False  # collided at call 20
    alive[5:, 2] = False  # too short after the cut
    keep = expert.good_prefix(alive, cut_before=3)
    assert keep.tolist() == [30, 17, 2]
    frames = np.zeros((30, 3, 4, 4, 3), np.uint8)
    poses = np.zeros((30, 3, 3), np.float32)
    out = expert.cut_drives(frames, poses, alive, expert.ExpertConfig(cut_before=3, min_drive=12))
    assert out["frames"].shape[0] == 47
    assert sorted(set(out["drive"].tolist())) == [0, 1]
    assert out["step"][:30].tolist() == list(range(30))


def test_expert_drives_the_real_env_collision_free():
    from vanderer_jax.env.env import VandererEnv

    cfg = get_preset("tiny").env
    env = VandererEnv(["town02"], cfg)
    tw = [towns.get_town("town02")]
    poses = expert.start_poses(tw[0], 21, 2)
    rgb, pose, alive, routes = expert.drive_batch(env, tw, np.zeros(2, np.int32), poses, 20,
                                                  expert.ExpertConfig(), np.random.default_rng(0))
    assert alive.all(), alive.sum(0)
    assert rgb.dtype == np.uint8 and rgb.std() > 1.0
    assert not any(_footprint_collides(tw[0], pose.reshape(-1, 3)))
    step_len = np.linalg.norm(np.diff(pose[:, :, :2], axis=0), axis=-1)
    assert np.median(step_len) > 3.5


# ----------------------------------------------------------------------------- actions


def nomad_reference_actions(poses_window, spacing, amin, amax):
    """NoMaD's data pipeline re-derived in numpy: to_local_coords -> get_delta -> / spacing ->
    normalize_data (x - min) / (max - min) * 2 - 1."""
    p0 = poses_window[0]
    c, s = np.cos(p0[2]), np.sin(p0[2])
    rot = np.array([[c, -s], [s, c]])
    local = (poses_window[:, :2] - p0[:2]) @ rot  # = R(-yaw) (p - p0), NoMaD's to_local_coords
    deltas = np.diff(local, axis=0) / spacing
    amin, amax = np.asarray(amin), np.asarray(amax)
    return (deltas - amin) / (amax - amin) * 2 - 1


def test_normalisation_matches_nomad_formula():
    from vanderer_jax import policy

    pc = get_preset("tiny").policy
    rng = np.random.default_rng(0)
    for _ in range(5):
        yaw = np.cumsum(rng.normal(0, 0.2, 9)) + rng.uniform(-3, 3)
        xy = np.cumsum(np.stack([5 * np.cos(yaw), 5 * np.sin(yaw)], -1), 0) + rng.uniform(-50, 50, 2)
        win = np.concatenate([xy, yaw[:, None]], -1).astype(np.float32)
        ref = nomad_reference_actions(win.astype(np.float64), pc.waypoint_spacing, pc.action_min, pc.action_max)
        got = np.asarray(ds.policy_actions(jnp.asarray(win), pc))
        np.testing.assert_allclose(got, ref, atol=2e-5)
        # the policy module's normalisation of metric deltas agrees, and the round trip is exact
        deltas_m = np.asarray(ds.future_deltas(jnp.asarray(win), 1.0))
        np.testing.assert_allclose(np.asarray(policy.normalize_deltas(deltas_m, pc)), got, atol=2e-5)
        wps = np.asarray(policy.actions_to_waypoints(jnp.asarray(got), pc))
        np.testing.assert_allclose(wps, np.cumsum(deltas_m, 0), atol=1e-3)


def test_world_model_action_matches_rollout_convention():
    from vanderer_jax import world_model

    pose0 = jnp.array([10.0, -3.0, 0.7])
    wps_robot = jnp.array([[4.0, 0.5], [8.5, 2.0]])
    world = ctl.robot_to_world(pose0, wps_robot)
    pose1 = jnp.array([world[0, 0], world[0, 1], 1.3])
    a = ds.wm_action(pose0, pose1, "chord")
    r = world_model.rollout_actions(wps_robot[:1][None], 1)[0, 0]
    np.testing.assert_allclose(np.asarray(a), np.asarray(r), atol=1e-5)
    p = ds.wm_action(pose0, pose1, "pose")
    assert float(p[2]) == pytest.approx(0.6, abs=1e-5)


# ----------------------------------------------------------------------------- windows and splits


def test_windows_never_cross_drive_boundaries():
    rng = np.random.default_rng(0)
    lengths = rng.integers(1, 40, 30)
    drive = np.repeat(np.arange(30), lengths)
    step = np.concatenate([np.arange(n) for n in lengths])
    idx = ds.window_index(drive, step, 4, 8)
    assert idx.size == int(np.sum(np.maximum(0, lengths - 11)))
    for i in idx:
        assert np.all(drive[i - 3:i + 9] == drive[i])
        assert np.all(np.diff(step[i - 3:i + 9]) == 1)
    # a gap in the steps of one drive also breaks windows
    step2 = step.copy()
    first = int(np.flatnonzero(lengths >= 30)[0])
    s0 = int(np.sum(lengths[:first]))
    step2[s0 + 15:s0 + lengths[first]] += 1
    idx2 = ds.window_index(drive, step2, 4, 8)
    assert not any(s0 + 4 <= i <= s0 + 22 and drive[i] == first and step2[i + 8] - step2[i - 3] != 11 for i in idx2)
    assert idx2.size < idx.size
    # samplers draw only from the index: gathered contexts stay in one drive
    poses = np.zeros((drive.size, 3), np.float32)
    poses[:, 0] = drive * 1000.0 + step * 5.0
    pc = get_preset("tiny").policy
    ctx, act = ds.sample_policy_batch(jax.random.PRNGKey(0), jnp.asarray(poses), jnp.asarray(poses),
                                      jnp.asarray(idx), 64, pc)
    ctx = np.asarray(ctx)
    assert np.all(np.diff(ctx[:, :, 0], axis=1) == pytest.approx(5.0))
    np.testing.assert_allclose(np.asarray(act), np.asarray(ds.normalize_deltas(
        jnp.array([1.0, 0.0]), pc.action_min, pc.action_max)) * np.ones((64, 8, 1)), atol=1e-5)


def test_wm_pairs_offsets_and_targets():
    drive = np.repeat(np.arange(3), 30)
    step = np.tile(np.arange(30), 3)
    poses = np.zeros((90, 3), np.float32)
    poses[:, 0] = step * 5.0
    lat = np.arange(90, dtype=np.float32)[:, None, None, None] * np.ones((1, 2, 2, 1), np.float32)
    idx = ds.window_index(drive, step, 4, 8)
    ctx, a, off, tgt = ds.sample_wm_batch(jax.random.PRNGKey(1), jnp.asarray(lat), jnp.asarray(poses),
                                          jnp.asarray(idx), 128, 4, 8)
    off = np.asarray(off)
    assert off.min() >= 1 and off.max() <= 8 and len(set(off.tolist())) > 4
    cur = np.asarray(ctx)[:, -1, 0, 0, 0]
    np.testing.assert_allclose(np.asarray(tgt)[:, 0, 0, 0], cur + off)
    np.testing.assert_allclose(np.asarray(a)[:, 0], 5.0 * off, atol=1e-4)
    np.testing.assert_allclose(np.asarray(a)[:, 1:], 0.0, atol=1e-5)


def test_val_split_is_by_drive_per_town():
    drive = np.concatenate([np.repeat(np.arange(10), 5), np.repeat(np.arange(10), 5) + 2 ** 20])
    town = np.repeat([0, 1], 50)
    m = ds.val_drive_mask(drive, town, 0.1)
    assert set(drive[m].tolist()) == {9, 2 ** 20 + 9}
    assert not ds.val_drive_mask(drive[:5], town[:5], 0.1).any()  # one drive: all train


# ----------------------------------------------------------------------------- format


def test_manifest_hash_changes_with_content(tmp_path):
    fr, po, dr, st = ds.synthetic_drives(2, 12, 16)
    a = ds.write_shard(str(tmp_path / "a"), "town01", 0, 0, fr, po, dr, st)
    b = ds.write_shard(str(tmp_path / "b"), "town01", 0, 0, fr, po, dr, st, compress=True)
    assert a["sha256"] == b["sha256"]  # content hash, not file bytes
    fr2 = fr.copy()
    fr2[3, 1, 1, 0] ^= 1
    c = ds.write_shard(str(tmp_path / "c"), "town01", 0, 0, fr2, po, dr, st)
    assert c["sha256"] != a["sha256"]
    m0 = ds.add_shard(ds.new_manifest(16, ["town01"]), a)
    m1 = ds.add_shard(ds.new_manifest(16, ["town01"]), c)
    assert m0["content_hash"] != m1["content_hash"]
    ds.write_manifest(str(tmp_path / "a"), m0)
    data = ds.load_expert_data(str(tmp_path / "a"), verify=True)
    assert len(data) == 24 and data.frames.dtype == np.uint8 and data.poses.shape == (24, 3)
    assert not [f for f in os.listdir(tmp_path / "a") if f.startswith(".tmp")]


def test_loader_errors_are_clear(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ds.load_expert_data(str(tmp_path / "nope"))
    os.makedirs(tmp_path / "empty")
    with pytest.raises(FileNotFoundError, match="vanderer collect"):
        ds.load_expert_data(str(tmp_path / "empty"))
    ds.write_synthetic(str(tmp_path / "d"), ["town01"], 2, 12, 16, all_towns=list(towns.TOWN_NAMES))
    with pytest.raises(ValueError, match="town 'town09'"):
        ds.load_expert_data(str(tmp_path / "d"), towns=["town09"])
    with pytest.raises(ValueError, match="unknown town"):
        col.parse_towns("town01,townX")


def test_encode_latents_equals_vae_encode():
    from vanderer_jax.nets import vae as vae_net

    vcfg = get_preset("tiny").vae
    params = vae_net.init_vae(jax.random.PRNGKey(0), vcfg)
    fr, _, _, _ = ds.synthetic_drives(1, 10, 32)
    import dataclasses

    cfg2 = dataclasses.replace(vcfg, scale_factor=2.5)
    z = ds.encode_latents(params, cfg2, fr, chunk=4)  # 10 frames in padded chunks of 4
    ref = np.asarray(vae_net.vae_encode(params, cfg2, fr))
    np.testing.assert_allclose(z, ref, rtol=1e-4, atol=1e-5)


# ----------------------------------------------------------------------------- collection


def _collect(out, frames, **kw):
    cfg = EnvConfig(image_size=8)
    env = KinematicEnv(["town01", "town02"], cfg)
    return col.collect(out, ["town01", "town02"], frames, cfg, batch=4, calls=16, seed=3, chunk_calls=8,
                       env=env, progress=False, log=lambda *a: None, **kw)


def test_collect_is_resumable_and_deterministic(tmp_path):
    full = _collect(str(tmp_path / "full"), 120)
    assert full["per_town"]["town01"]["frames"] >= 60 and full["per_town"]["town02"]["frames"] >= 60
    # an interrupted run: stop after the first round, then resume
    part = str(tmp_path / "part")
    m1 = _collect(part, 120, max_rounds=1)
    assert m1["frames"] < full["frames"]
    first_files = {r["file"]: r["sha256"] for r in m1["shards"]}
    m2 = _collect(part, 120)
    assert m2["content_hash"] == full["content_hash"]
    for f, h in first_files.items():  # finished shards are kept
        assert {r["file"]: r["sha256"] for r in m2["shards"]}[f] == h
    # a finished collection is a no-op; asking for more continues it
    m3 = _collect(part, 120)
    assert m3["content_hash"] == full["content_hash"] and m3["last_run"]["rounds"] == 0
    m4 = _collect(part, 200)
    assert m4["frames"] > full["frames"]
    with open(os.path.join(part, "manifest.json")) as f:
        assert json.load(f)["content_hash"] == m4["content_hash"]
    d = ds.load_expert_data(part, split="all")
    assert d.num_drives == m4["drives"]
    with pytest.raises(ValueError, match="seed"):
        col.collect(part, ["town01"], 10, EnvConfig(image_size=8), batch=4, calls=16, seed=4,
                    env=KinematicEnv(["town01"], EnvConfig(image_size=8)), progress=False)
    with pytest.raises(ValueError, match="arc_tangent_scale"):  # nor with another expert
        _collect(part, 400, ecfg=expert.ExpertConfig(arc_tangent_scale=1.5))


def test_lane_offset_moves_the_expert_left_of_the_lane_centre_everywhere():
    """`ExpertConfig.lane_offset_m` moves the expert's route that far left of its lane's centre
    line on the open road (the lane matcher reads -offset, + = right), ramped in from the car's
    start, and keeps the same distance to the clean route through the junction arcs too; with
    route noise the offset adds to it."""
    from vanderer_jax.data import recovery

    town = towns.get_town("town03")
    g = planner.RoadGraph.from_town(town)
    pose = town.start_poses(5, 1)[0]
    clean = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), expert.ExpertConfig())
    left = expert.plan_route(town, g, pose, 800.0, np.random.default_rng(4), expert.ExpertConfig(lane_offset_m=0.4))
    lp, lt, _ = recovery.lane_points(town)

    def lane_offset(poly):
        t = np.gradient(poly.astype(np.float64), axis=0)
        t /= np.linalg.norm(t, axis=1, keepdims=True)
        ok = ~recovery.near_node(poly, town)
        return recovery.match(poly.astype(np.float64), t, lp, lt)[2], ok

    o_clean, ok_clean = lane_offset(clean)
    o_left, ok_left = lane_offset(left)
    assert np.abs(np.median(o_clean[ok_clean])) < 0.02
    after_ramp = ok_left & (np.arange(len(left)) * 0.5 > expert.LANE_OFFSET_RAMP_M + 1.0)
    assert after_ramp.sum() > 200
    np.testing.assert_allclose(np.median(o_left[after_ramp]), -0.4, atol=0.03)
    assert np.percentile(np.abs(o_left[after_ramp] + 0.4), 90) < 0.1
    # the junction arcs move with it: every point stays ~0.4 m from the clean route
    dense = planner.resample_polyline(clean, 0.05)
    gap = np.min(np.linalg.norm(left[40:, None] - dense[None], axis=-1), axis=1)
    assert np.percentile(gap, 5) > 0.3 and np.percentile(gap, 95) < 0.45
    assert np.linalg.norm(left[0] - clean[0]) < 0.05  # it starts where the car is
    with pytest.raises(ValueError, match="lane_offset_m"):
        expert.ExpertConfig(lane_offset_m=1.2)


def _town01_lane_drive():
    """One drive along town01's longest lane on its centre line, a pose every 5 m: (town,
    lane tangents, poses (n, 3), drive, step, town index)."""
    town = towns.get_town("town01")
    lane = max(town.lane_polylines, key=lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    pts = towns._resample(np.asarray(lane, np.float64), 5.0)
    tan = towns._tangents(pts)
    n = len(pts)
    poses = np.concatenate([pts, np.arctan2(tan[:, 1], tan[:, 0])[:, None]], 1).astype(np.float32)
    return town, tan, poses, np.zeros(n, np.int64), np.arange(n, dtype=np.int32), np.zeros(n, np.int32)


def test_recovery_labels_decay_to_the_line_the_expert_keeps_to():
    """With `centre_offset_m` c the open-road labels go c + (o_0 - c) exp(-s_k / L): a car on the
    lane centre is led 0.4 m left when the expert kept 0.4 m left (c = -0.4)."""
    from vanderer_jax.data import recovery

    town, tan, poses, drive, step, tid = _town01_lane_drive()
    n = len(poses)
    fut0, rel = recovery.recovery_futures(poses, drive, step, tid, ("town01",), 8, 5.0)
    fut, rel2 = recovery.recovery_futures(poses, drive, step, tid, ("town01",), 8, 5.0, centre_offset_m=-0.4)
    np.testing.assert_array_equal(rel, rel2)
    ok, _, _ = recovery.open_road_offsets(poses.astype(np.float64), town)
    whole = [i for i in range(n - 8) if ok[i:i + 9].all()]
    assert len(whole) >= 5
    lp, lt, _ = recovery.lane_points(town)
    head = np.stack([np.cos(fut[whole, 8, 2]), np.sin(fut[whole, 8, 2])], 1).astype(np.float64)
    got = recovery.match(fut[whole, 8, :2].astype(np.float64), head, lp, lt)[2]
    np.testing.assert_allclose(got, -0.4 * (1.0 - np.exp(-40.0 / 5.0)), atol=0.03)
    np.testing.assert_allclose(fut0[whole, 8, :2], poses[[i + 8 for i in whole], :2], atol=0.02)  # c = 0: on the centre


def test_recovery_labels_bring_the_offset_back_and_keep_the_progress():
    """Poses along a long lane of town01 with a sinusoidal sideways offset: every window that
    starts on the open road gets future waypoints whose offset is o_0 exp(-s_k / L) (measured by
    the lane matcher), at the same progress along the lane; a window that starts in a junction,
    and every label through `sample_policy_batch(futures=None)`, keeps the driven poses."""
    from vanderer_jax.data import recovery

    town = towns.get_town("town01")
    lane = max(town.lane_polylines, key=lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    pts = towns._resample(np.asarray(lane, np.float64), 5.0)
    tan = towns._tangents(pts)
    n = len(pts)
    s = 5.0 * np.arange(n)
    offset = 0.4 * np.sin(s / 23.0) + 0.1
    xy = pts + offset[:, None] * np.stack([tan[:, 1], -tan[:, 0]], 1)
    poses = np.concatenate([xy, np.arctan2(tan[:, 1], tan[:, 0])[:, None]], 1).astype(np.float32)
    drive, step, tid = np.zeros(n, np.int64), np.arange(n, dtype=np.int32), np.zeros(n, np.int32)
    fut, relabel = recovery.recovery_futures(poses, drive, step, tid, ("town01",), 8, 5.0)
    assert fut.shape == (n, 9, 3) and relabel.any() and not relabel.all()  # the lane ends at junctions
    lp, lt, _ = recovery.lane_points(town)

    def lane_offset(p):
        return recovery.match(p[:, :2].astype(np.float64), np.stack([np.cos(p[:, 2]), np.sin(p[:, 2])], 1), lp, lt)[2]

    ok, _, _ = recovery.open_road_offsets(poses.astype(np.float64), town)
    whole = [i for i in range(n - 8) if ok[i:i + 9].all()]
    assert len(whole) >= 5
    o0 = lane_offset(poses)
    for k in (1, 3, 8):
        got = lane_offset(fut[whole, k])
        dist = np.array([np.linalg.norm(np.diff(poses[i:i + k + 1, :2], axis=0), axis=1).sum() for i in whole])
        np.testing.assert_allclose(got, o0[whole] * np.exp(-dist / 5.0), atol=0.02)
        along = np.sum((fut[whole, k, :2] - poses[[i + k for i in whole], :2]) * tan[[i + k for i in whole]], axis=1)
        np.testing.assert_allclose(along, 0.0, atol=1e-3)  # moved sideways only
    for i in np.flatnonzero(~relabel[: n - 8]):
        np.testing.assert_array_equal(fut[i], poses[i:i + 9])
    np.testing.assert_array_equal(fut[:, 0], poses)
    rows = np.array([n - 1, 0, 7, 3, 7])  # some windows only (any order, repeats): the same rows
    fr, rr = recovery.recovery_futures(poses, drive, step, tid, ("town01",), 8, 5.0, rows=rows)
    np.testing.assert_array_equal(fr, fut[rows])
    np.testing.assert_array_equal(rr, relabel[rows])
    with pytest.raises(ValueError, match="length_m"):
        recovery.recovery_futures(poses, drive, step, tid, ("town01",), 8, 0.0)
    # the sampler reads the label windows when given them, the driven poses otherwise
    pcfg = get_preset("tiny").policy
    obs = np.zeros((n, 2), np.float32)
    index = ds.window_index(drive, step, pcfg.context_frames, pcfg.horizon)
    key = jax.random.key(0)
    _, a_driven = ds.sample_policy_batch(key, obs, poses, index, 16, pcfg)
    driven = poses[np.minimum(np.arange(n)[:, None] + np.arange(9)[None], n - 1)]
    _, a_same = ds.sample_policy_batch(key, obs, poses, index, 16, pcfg, futures=driven)
    _, a_rec = ds.sample_policy_batch(key, obs, poses, index, 16, pcfg, futures=fut)
    np.testing.assert_allclose(a_same, a_driven, atol=1e-6)
    assert not np.allclose(a_rec, a_driven)


def test_junction_windows_are_those_that_reach_a_node_disc():
    """Three drives: one on the open road, one that starts at a junction node, one that ends at
    it. A window counts when one of its own drive's poses (itself and the next `horizon`) lies in
    a node disc, not when the next drive's first pose does."""
    from vanderer_jax.data import recovery

    town = towns.get_town("town01")
    nodes, radius = np.asarray(town.nodes), np.asarray(town.node_radius)
    lane = max(town.lane_polylines, key=lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    mid = np.asarray(lane[len(lane) // 2], np.float64)
    assert np.all(np.linalg.norm(nodes - mid, axis=1) > radius + 10.0)  # open road
    far, at_node = np.tile(np.r_[mid, 0.0], (10, 1)), np.r_[nodes[0], 0.0][None]
    poses = np.concatenate([far, at_node, far[:4], far, at_node]).astype(np.float32)
    drive = np.repeat([0, 1, 2], [10, 5, 11]).astype(np.int64)
    step = np.concatenate([np.arange(10), np.arange(5), np.arange(11)]).astype(np.int32)
    tid = np.zeros(len(poses), np.int32)
    got = recovery.junction_windows(poses, drive, step, tid, ("town01",), np.arange(len(poses)), 8)
    want = np.zeros(len(poses), bool)
    want[10] = True  # drive 1: only the window at the node (the later ones start after it)
    want[15 + 2:] = True  # drive 2: the windows from its frame 2 on reach its frame 10
    np.testing.assert_array_equal(got, want)
    # with horizon 9 drive 2's frame 1 reaches the node too, its frame 0 does not
    got9 = recovery.junction_windows(poses, drive, step, tid, ("town01",), np.array([16, 15]), 9)
    np.testing.assert_array_equal(got9, [True, False])


def test_turn_windows_are_those_whose_label_turns_and_window_repeat_takes_the_larger_repeat():
    """One drive straight along +x for 10 calls, then its heading turns left 15 degrees a call
    (wrapping past 180 degrees), and a second drive that stops before a window's end. A window
    turns when its last label pose's heading differs by >= 30 degrees from its own, either way
    round the circle; one that runs into the next drive never does. `window_repeat` gives turning
    windows the turn repeat, and the larger one where a junction repeat applies too."""
    from vanderer_jax.data import recovery

    yaw = np.concatenate([np.zeros(10), np.radians(15.0) * np.arange(1, 21), np.zeros(5)])
    yaw = np.angle(np.exp(1j * yaw))
    poses = np.stack([np.arange(35.0), np.zeros(35), yaw], 1).astype(np.float32)
    drive = np.repeat([0, 1], [30, 5]).astype(np.int64)
    step = np.concatenate([np.arange(30), np.arange(5)]).astype(np.int32)
    got = recovery.turn_windows(poses, drive, step, np.arange(35), 4)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (np.r_[yaw, np.zeros(4)][4:39] - yaw)))))
    want = (dyaw >= 30.0 - 1e-4) & (np.arange(35) + 4 < 30)
    np.testing.assert_array_equal(got, want)
    assert not got[:7].any() and got[7:26].all()  # the first turning window ends 2 calls into the turn
    assert got[20]  # 15 x 11..15 degrees: the heading wraps past 180 degrees inside this window

    data = types.SimpleNamespace(poses=poses, drive=drive, step=step, town=np.zeros(35, np.int32),
                                 town_names=("town01",))
    idx = ds.window_index(drive, step, 1, 4)
    rep, info = recovery.window_repeat(data, 1, 4, junction_repeat=1, turn_repeat=3)
    assert set(np.unique(rep)) == {1, 3} and info["turn_windows"] == int(got[idx].sum())
    np.testing.assert_array_equal(rep[idx] == 3, got[idx])
    assert recovery.repeat_manifest(info) == {"turn_repeat": {k: info[k] for k in (
        "turn_repeat", "windows", "turn_windows", "turn_share", "turn_deg")}}  # no junction entry at repeat 1
    with pytest.raises(ValueError):
        recovery.window_repeat(data, 1, 4, turn_repeat=0)


def test_perturbed_windows_turn_and_shift_the_car_and_label_the_way_back():
    """Along a long lane of town01: each perturbed window's car is turned <= the yaw bound and
    shifted with its stadium clear of the curb, its context carries the perturbation whole or
    ramped in from the driven oldest pose, and its labels start at the perturbed pose and bring
    the offset back as o exp(-s / L)."""
    from vanderer_jax.data import recovery

    town, tan, poses, drive, step, tid = _town01_lane_drive()
    n = len(poses)
    index = ds.window_index(drive, step, 4, 8)
    frames, ctx, fut = recovery.perturbed_windows(poses, drive, step, tid, ("town01",), index, 12, 8, 5.0,
                                                  np.random.default_rng(0), yaw_max_deg=30.0, offset_max_m=1.0)
    assert len(frames) == len(set(frames.tolist())) > 3 and ctx.shape == (len(frames), 4, 3)
    np.testing.assert_array_equal(fut[:, 0], ctx[:, -1])
    psi = np.degrees(poses[frames, 2] - ctx[:, -1, 2])
    assert np.all(np.abs(psi) <= 30.0 + 1e-4) and np.abs(psi).max() > 5.0
    ok, off, _ = recovery.open_road_offsets(ctx[:, -1].astype(np.float64), town)
    r, half = towns.CAR_WIDTH / 2, towns.CAR_LENGTH / 2 - towns.CAR_WIDTH / 2
    assert ok.all() and np.all(np.abs(off) <= town.lane_width / 2 - r - half * np.abs(np.sin(np.radians(psi))) + 1e-4)
    # the oldest context pose: the driven one (ramped) or perturbed alike (whole)
    d_old = np.linalg.norm(ctx[:, 0, :2] - poses[frames - 3, :2], axis=1)
    d_now = np.linalg.norm(ctx[:, -1, :2] - poses[frames, :2], axis=1)
    ramped = d_old < 1e-5
    assert np.all(ramped | (np.abs(d_old - d_now) < 1e-3))
    # the labels come back: one call ahead the offset is o exp(-5 m / 5 m) (where the lane matcher sees it)
    ok1, off1, _ = recovery.open_road_offsets(fut[:, 1].astype(np.float64), town)
    np.testing.assert_allclose(off1[ok1], off[ok1] * np.exp(-1.0), atol=0.05)


def test_junction_perturbed_windows_leave_the_expert_path_and_label_the_way_back_onto_it():
    """Along an expert route that turns through a town01 junction: every window starts in a node
    disc, its car is turned <= the yaw bound and shifted <= the offset bound along the driven
    pose's right normal, its context poses are clear of the town's boxes, and its labels run from
    the perturbed pose back onto the driven path as d exp(-s_k / L) along each waypoint's normal
    (re-derived here from the driven poses)."""
    from vanderer_jax.data import recovery

    town = towns.get_town("town01")
    node = next(i for i in range(len(town.nodes)) if len(town.successors(i)) >= 3)
    a, b = town.successors(node)[:2]
    pl = towns._resample(np.asarray(towns.route_polyline(town, [a, node, b]), np.float64), 2.0)
    tan = towns._tangents(pl)
    poses = np.concatenate([pl, np.arctan2(tan[:, 1], tan[:, 0])[:, None]], 1).astype(np.float32)
    n = len(poses)
    drive, step, tid = np.zeros(n, np.int64), np.arange(n, dtype=np.int32), np.zeros(n, np.int32)
    index = ds.window_index(drive, step, 4, 8)
    L = 5.0
    frames, ctx, fut = recovery.junction_perturbed_windows(
        poses, drive, step, tid, ("town01",), index, 40, 8, L, np.random.default_rng(1),
        yaw_max_deg=45.0, offset_max_m=1.5)
    assert 5 < len(frames) <= 40 and len(set(frames.tolist())) == len(frames)
    assert ctx.shape == (len(frames), 4, 3) and fut.shape == (len(frames), 9, 3)
    assert recovery.near_node(poses[frames, :2], town).all()
    assert set(frames.tolist()) <= set(index.tolist())
    p = poses.astype(np.float64)
    nrm = np.stack([np.sin(p[frames, 2]), -np.cos(p[frames, 2])], 1)
    rel = ctx[:, -1, :2] - p[frames, :2]
    d = np.sum(rel * nrm, axis=1)
    np.testing.assert_allclose(np.sum(rel * tan[frames], axis=1), 0.0, atol=1e-3)  # sideways only
    assert np.all(np.abs(d) <= 1.5 + 1e-4) and np.abs(d).max() > 0.3
    psi = np.degrees(np.angle(np.exp(1j * (p[frames, 2] - ctx[:, -1, 2]))))
    assert np.all(np.abs(psi) <= 45.0 + 1e-3) and np.abs(psi).max() > 10.0
    assert not recovery.cars_collide(town, ctx.reshape(-1, 3), 0.1).any()
    np.testing.assert_array_equal(fut[:, 0], ctx[:, -1])
    for k in (1, 4, 8):
        s = np.array([np.linalg.norm(np.diff(p[f:f + k + 1, :2], axis=0), axis=1).sum() for f in frames])
        nk = np.stack([np.sin(p[frames + k, 2]), -np.cos(p[frames + k, 2])], 1)
        want = p[frames + k, :2] + (d * np.exp(-s / L))[:, None] * nk
        np.testing.assert_allclose(fut[:, k, :2], want, atol=1e-3)
        np.testing.assert_allclose(fut[:, k, 2], p[frames + k, 2], atol=1e-6)
    # whole or ramped in: the oldest context pose is the driven one or shifted as the current one
    d_old = np.linalg.norm(ctx[:, 0, :2] - p[frames - 3, :2], axis=1)
    assert np.all((d_old < 1e-4) | (np.abs(d_old - np.abs(d)) < 1e-3))
    # a wide shift puts some cars on the curb: those are redrawn or dropped, never returned
    _, ctx_w, _ = recovery.junction_perturbed_windows(
        poses, drive, step, tid, ("town01",), index, 40, 8, L, np.random.default_rng(2), offset_max_m=6.0)
    assert not recovery.cars_collide(town, ctx_w.reshape(-1, 3), 0.1).any()
    far = index[~recovery.near_node(poses[index, :2], town)]
    with pytest.raises(ValueError, match="junction disc"):
        recovery.junction_perturbed_windows(poses, drive, step, tid, ("town01",), far, 4, 8, L,
                                            np.random.default_rng(0))
    with pytest.raises(ValueError, match="yaw_max_deg"):
        recovery.junction_perturbed_windows(poses, drive, step, tid, ("town01",), index, 4, 8, L,
                                            np.random.default_rng(0), yaw_max_deg=95.0)
