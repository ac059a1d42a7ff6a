"""Towns, lanes, routes, start poses and the MJCF/MJX model of the car in a town."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import maps, mjcf, towns

mujoco = pytest.importorskip("mujoco")
mjx = pytest.importorskip("mujoco.mjx")


@pytest.fixture(scope="module", params=towns.TOWN_NAMES)
def town(request):
    return towns.get_town(request.param)


def test_town_arrays(town):
    B = town.num_boxes
    assert 200 <= town.extent <= 600
    assert 50 < B <= mjcf.MAX_BOXES
    assert town.boxes.shape == (B, 7) and town.boxes.dtype == np.float32
    assert town.box_rgb.shape == (B, 3) and town.box_rgb.dtype == np.float32
    assert np.all((town.box_rgb >= 0) & (town.box_rgb <= 1))
    assert town.box_pattern.dtype == np.int32 and town.box_collidable.dtype == bool
    assert np.all(town.boxes[:, 3:6] > 0)
    assert np.all((town.boxes[:, :2] > 0) & (town.boxes[:, :2] < town.extent))
    assert np.all(town.boxes[:, 2] - town.boxes[:, 5] >= -1e-4)  # nothing below the ground
    J, E = len(town.nodes), len(town.edges)
    assert town.nodes.shape == (J, 2) and town.edges.shape == (E, 2) and town.edge_length.shape == (E,)
    assert np.all(town.edge_length > 20)
    assert len(town.lane_polylines) == len(town.lane_edge) == len(town.lane_road)
    R = town.ground.shape[0]
    assert town.ground.shape == (R, R, 3) and town.ground.dtype == np.uint8
    assert R * town.ground_res == pytest.approx(town.extent, abs=town.ground_res)
    # strongly varied colours: building hues cover the wheel
    b = town.box_kind == towns.KIND_BUILDING
    hue = np.array([__import__("colorsys").rgb_to_hsv(*c)[0] for c in town.box_rgb[b]])
    assert np.histogram(hue, bins=6, range=(0, 1))[0].min() > 0
    assert len(np.unique(town.box_pattern[b])) >= 4


def test_box_counts_distinct_characters():
    counts = {n: towns.get_town(n).num_boxes for n in towns.TOWN_NAMES}
    assert all(c <= mjcf.MAX_BOXES for c in counts.values())
    t3, t2 = towns.get_town("town03"), towns.get_town("town02")
    assert t3.extent > t2.extent
    assert any(t3.edge_oneway)  # the roundabout
    assert np.all(towns.get_town("town05").edge_lanes == 2)  # wide multi-lane grid
    deg = np.bincount(towns.get_town("town01").edges.ravel())
    assert np.sum(deg == 3) >= 8 and np.sum(deg == 4) == 0  # T-junctions
    assert np.sum(towns.get_town("town04").box_kind == towns.KIND_TRUNK) > 40  # trees along the loop
    for n in towns.TOWN_NAMES:
        assert np.sum(towns.get_town(n).box_kind == towns.KIND_TOWER) == 2  # one tower (shaft + top)


def test_unknown_town():
    with pytest.raises(ValueError, match="town01, town02"):
        towns.get_town("town9")


def test_deterministic():
    for name in ("town02", "town04"):
        a = towns.get_town(name)
        b = towns.build_town(towns.SPECS[name]())
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.box_rgb, b.box_rgb)
        np.testing.assert_array_equal(a.ground, b.ground)
        for p, q in zip(a.lane_polylines, b.lane_polylines):
            np.testing.assert_array_equal(p, q)
    assert towns.get_town("town02") is towns.get_town("town02")


def test_start_poses(town):
    p = town.start_poses(0, 16)
    assert p.shape == (16, 3) and p.dtype == np.float32
    np.testing.assert_array_equal(p, town.start_poses(0, 16))
    assert not np.allclose(p[:4], town.start_poses(1, 4))
    pts = np.concatenate(town.lane_polylines)
    tan = np.concatenate([np.gradient(pl, axis=0) for pl in town.lane_polylines])
    for x, y, yaw in p:
        d = np.linalg.norm(pts - [x, y], axis=1)
        i = int(np.argmin(d))
        assert d[i] < 0.75  # on a lane (polyline points are ~1 m apart)
        assert np.cos(yaw - math.atan2(tan[i, 1], tan[i, 0])) > 0.98  # heading along it
        assert not towns.car_collides(town, x, y, yaw)
    with pytest.raises(ValueError):
        town.start_poses(0, 0)


def test_graph_strongly_connected(town):
    J = len(town.nodes)
    for s in (0, J // 2, J - 1):
        seen, stack = {s}, [s]
        while stack:
            for w in town.successors(stack.pop()):
                if w not in seen:
                    seen.add(w)
                    stack.append(w)
        assert len(seen) == J


def test_route_polyline_continuous_and_drivable(town):
    """Random routes are continuous, smooth-ish, and the car's footprint along them hits nothing."""
    rng = np.random.default_rng(0)
    for trial in range(6):
        path = [int(rng.integers(len(town.nodes)))]
        while len(path) < 6:
            nxt = [w for w in town.successors(path[-1]) if len(path) < 2 or w != path[-2]]
            path.append(int(rng.choice(nxt)))
        pl = towns.route_polyline(town, path, lane=int(rng.choice([0, -1])))
        step = np.linalg.norm(np.diff(pl, axis=0), axis=1)
        assert step.max() < 1.05 and step.min() > 0.3
        tg = np.gradient(pl, axis=0)
        heading = np.unwrap(np.arctan2(tg[:, 1], tg[:, 0]))
        assert np.abs(np.diff(heading)).max() < 0.35  # no kinks: < 20 degrees per metre
        for i in range(0, len(pl), 3):
            assert not towns.car_collides(town, pl[i, 0], pl[i, 1], heading[i], margin=0.0), (path, i)
    with pytest.raises(ValueError, match="no lane"):
        towns.route_polyline(town, [0, 0])


def test_arc_tangent_scale_reshapes_only_the_junction_arcs(town):
    """`arc_tangent_scale` changes the Hermite arc between two lanes and nothing else; its
    default is the shape the data were collected with (0.9)."""
    v = next(v for v in range(len(town.nodes)) if len(town.successors(v)) >= 3)
    a = next(int(a) for a, b in town.lane_edge if b == v)
    moved = []
    for b in (w for w in town.successors(v) if w != a):
        base = towns.route_polyline(town, [a, v, b], step=0.5)
        np.testing.assert_array_equal(base, towns.route_polyline(town, [a, v, b], step=0.5, arc_tangent_scale=0.9))
        wide = towns.route_polyline(town, [a, v, b], step=0.5, arc_tangent_scale=1.5)
        np.testing.assert_allclose(base[[0, -1]], wide[[0, -1]], atol=1e-4)  # same lanes, same ends
        moved.append(np.linalg.norm(base[:, None] - wide[None], axis=-1).min(1).max())
    assert max(moved) > 0.1  # a turn's arc moved (a straight one stays the straight line)


@pytest.mark.parametrize("arc_tangent_scale", [towns.ARC_TANGENT_SCALE, 1.5])
def test_every_way_through_every_junction_is_clear(town, arc_tangent_scale):
    """Each turn `route_polyline` can take through each junction (every lane choice, no U-turns)
    leaves the car's footprint clear of every collidable box, corner curbs included; for the
    shipped data's arc shape and for the wider arcs (1.5) the collector offers."""
    for v in range(len(town.nodes)):
        into = sorted({int(a) for a, b in town.lane_edge if b == v})
        for a in into:
            for b in town.successors(v):
                if b == a:
                    continue
                for lane in (0, -1):
                    pl = towns.route_polyline(town, [a, v, b], lane=lane, arc_tangent_scale=arc_tangent_scale)
                    tg = np.gradient(pl, axis=0)
                    heading = np.arctan2(tg[:, 1], tg[:, 0])
                    near = np.linalg.norm(pl - town.nodes[v], axis=1) < town.node_radius[v] + 10
                    for (x, y), h in zip(pl[near], heading[near]):
                        assert not towns.car_collides(town, x, y, h, margin=0.0), \
                            (town.name, a, v, b, lane, x, y)


def test_curbs_close_every_junction_corner(town):
    """Issue #3: around every junction the curbs leave openings only where the roads enter. In a
    window round the junction, the free space a car fits through (collidable footprints grown by
    0.8 m, under half the car's width) reached from the junction's centre holds no point of a block
    interior (farther than the asphalt + two sidewalk widths + 1 m from every road's centre line:
    a corner curb may stand back from a tight turn by up to one sidewalk width)."""
    cv2 = pytest.importorskip("cv2")
    res, grow = 0.2, 0.8
    col = town.collision_boxes
    quads = towns.box_corners_2d(col)
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * int(grow / res) + 1,) * 2)
    leaks = []
    for v in range(len(town.nodes)):
        half = float(town.node_radius[v]) + town.sidewalk + 14.0
        o = town.nodes[v].astype(np.float64) - half
        n = int(round(2 * half / res))

        def px(pts):
            return np.round((np.asarray(pts, np.float64) - o) / res * 16).astype(np.int32)

        wall = np.zeros((n, n), np.uint8)
        near = np.abs(col[:, :2] - town.nodes[v]).max(1) < half + np.hypot(col[:, 3], col[:, 4])
        for q in quads[near]:
            cv2.fillConvexPoly(wall, px(q), 1, lineType=cv2.LINE_8, shift=4)
        free = (cv2.dilate(wall, kern) == 0).astype(np.uint8)
        road = np.zeros((n, n), np.uint8)
        for k, pl in enumerate(town.edge_polylines):
            w = 2 * (town.edge_halfwidth[k] + 2 * town.sidewalk + 1.0) / res
            cv2.polylines(road, [px(pl)], False, 1, thickness=int(round(w)), lineType=cv2.LINE_8, shift=4)
        seed = tuple(int(c) for c in np.round((town.nodes[v] - o) / res))
        assert free[seed[1], seed[0]], (town.name, v)
        _, lab = cv2.connectedComponents(free, connectivity=8)
        reached = lab == lab[seed[1], seed[0]]
        bad = reached & (road == 0)
        if bad.any():
            leaks.append((v, int(bad.sum())))
    assert not leaks, f"{town.name}: junctions (node, leaked cells) whose curbs do not close: {leaks}"


def test_draw_map(town):
    t = town
    path = towns.route_polyline(t, [int(t.edges[0, 0]), int(t.edges[0, 1])])
    img = maps.draw_map(t, path=path, size_px=200)
    assert img.shape == (200, 200, 3) and img.dtype == np.uint8
    red = (img[..., 0] > 180) & (img[..., 1] < 60) & (img[..., 2] < 60)
    assert red.sum() > 10
    with pytest.raises(ValueError):
        maps.draw_map(t, path=np.zeros((3,)))


def test_mjcf_compiles_same_shapes():
    """Every town compiles in MuJoCo with the same sizes, and gives identical MJX array shapes."""
    shapes = None
    for name in towns.TOWN_NAMES:
        t = towns.get_town(name)
        xml = mjcf.build_mjcf(t)
        assert "<material" in xml and 'integrator="Euler"' in xml and "max_geom_pairs" in xml
        m = mjcf.build_model(t)
        assert (m.ngeom, m.nq, m.nv, m.nu, m.ncam) == (mjcf.MAX_GEOMS, 3, 3, 3, 1)
        assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(3)] == ["car_x", "car_y", "car_yaw"]
        assert [mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_ACTUATOR, j) for j in range(3)] == ["act_vx", "act_vy", "act_wz"]
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "car_geom") == mjcf.CAR_BOX_GEOM
        assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "car_collider") == mjcf.CAR_GEOM
        np.testing.assert_allclose(m.geom_size[mjcf.CAR_BOX_GEOM], mjcf.CAR_HALF)
        assert m.opt.timestep == pytest.approx(0.05)
        np.testing.assert_allclose(m.body_quat[1], [1, 0, 0, 0])  # car frame not rotated
        # visual boxes at the slots the renderer uses, colliding with nothing
        B, C = t.num_boxes, len(t.collision_boxes)
        g = np.arange(B) + mjcf.BOX_GEOM_OFFSET
        np.testing.assert_allclose(m.geom_pos[g], t.boxes[:, :3], atol=1e-4)
        np.testing.assert_allclose(m.geom_size[g], t.boxes[:, 3:6], rtol=1e-5)
        assert np.all(m.geom_conaffinity[:mjcf.COLLIDER_GEOM_OFFSET] == 0)
        assert np.all(m.geom_contype[:mjcf.CAR_BOX_GEOM] == 0)
        # collision proxies, then padding that never collides
        gc = np.arange(C) + mjcf.COLLIDER_GEOM_OFFSET
        np.testing.assert_allclose(m.geom_pos[gc], t.collision_boxes[:, :3], atol=1e-4)
        assert np.all(m.geom_conaffinity[gc] == 1)
        assert np.all(m.geom_conaffinity[mjcf.COLLIDER_GEOM_OFFSET + C:mjcf.CAR_GEOM] == 0)
        assert m.geom_contype[mjcf.CAR_BOX_GEOM] == 0
        assert set(t.collision_source.tolist()) == set(np.nonzero(t.box_collidable)[0].tolist())
        assert m.geom_contype[mjcf.CAR_GEOM] == 1 and m.geom_conaffinity[mjcf.CAR_GEOM] == 0
        mx = mjx.put_model(m)
        s = jax.tree.map(lambda a: (a.shape, a.dtype) if hasattr(a, "shape") else a, mx)
        leaves = jax.tree.leaves(s, is_leaf=lambda x: isinstance(x, tuple))
        if shapes is None:
            shapes = leaves
        else:
            assert [l for l in leaves if isinstance(l, tuple)] == [l for l in shapes if isinstance(l, tuple)]


def test_pose_helpers():
    q = mjcf.qpos_for_pose(1.0, 2.0, 0.5)
    np.testing.assert_allclose(q, [1, 2, 0.5])
    x, y, yaw = mjcf.car_pose_from_qpos(jnp.asarray(np.stack([q, q + 1])))
    np.testing.assert_allclose(np.asarray(x), [1, 2])
    qj = mjcf.qpos_for_pose(jnp.float32(1.0), jnp.float32(2.0), jnp.float32(0.5))
    assert isinstance(qj, jax.Array) and qj.shape == (3,)


def _wall_setup(town):
    """A car 6 m in front of a building's back face, heading at it."""
    bi = int(np.nonzero(town.box_kind == towns.KIND_BUILDING)[0][0])
    b = town.boxes[bi]
    n = np.array([-math.sin(b[6]), math.cos(b[6])])  # the building's local +y
    p0 = b[:2] - n * (b[4] + 6.0)
    return bi, b, n, np.array([p0[0], p0[1], math.atan2(n[1], n[0])])


def _building_geoms(town, bi):
    return {int(j) + mjcf.COLLIDER_GEOM_OFFSET for j in np.nonzero(town.collision_source == bi)[0]}


def test_car_hits_wall_mujoco():
    t = towns.get_town("town01")
    m = mjcf.build_model(t)
    d = mujoco.MjData(m)
    bi, b, n, q0 = _wall_setup(t)
    walls = _building_geoms(t, bi)
    d.qpos[:] = q0
    speeds, gaps, contact = [], [], False
    for _ in range(60):
        d.ctrl[:] = [5 * n[0], 5 * n[1], 0.0]
        mujoco.mj_step(m, d)
        speeds.append(float(d.qvel[:2] @ n))
        gaps.append(-float((d.qpos[:2] - b[:2]) @ n) - b[4] - mjcf.CAR_HALF[0])
        for i in range(d.ncon):
            g = {int(d.contact[i].geom1), int(d.contact[i].geom2)}
            contact |= mjcf.CAR_GEOM in g and bool(g & walls)
    assert speeds[2] > 4.5  # tracks the commanded velocity within a few steps
    assert contact
    # contacts are found once the geoms overlap, so the first contact step may sink up to one
    # step's travel (5 m/s x 0.05 s); then the car is pushed back out and rests at the wall
    assert min(gaps) > -0.3 and abs(gaps[-1]) < 0.02
    assert abs(speeds[-1]) < 0.05


def test_car_crashes_mjx_match_mujoco():
    """MJX (one jit, vmapped over 6 drives) stops at a wall like MuJoCo C and follows C's
    trajectories in 5 random crash drives (sliding along curbs, hitting corners)."""
    t = towns.get_town("town01")
    m = mjcf.build_model(t)
    mx = mjx.put_model(m)
    bi, b, n, q0 = _wall_setup(t)
    rng = np.random.default_rng(1)
    q = np.concatenate([q0[None], t.start_poses(5, 5)]).astype(np.float64)
    ang = rng.uniform(0, 2 * np.pi, 5)
    u = np.concatenate([[[5 * n[0], 5 * n[1], 0.0]],
                        np.stack([6 * np.cos(ang), 6 * np.sin(ang), rng.uniform(-0.8, 0.8, 5)], 1)])
    steps = 50
    ref = np.zeros((6, steps, 3))
    for i in range(6):
        d = mujoco.MjData(m)
        d.qpos[:] = q[i]
        for k in range(steps):
            d.ctrl[:] = u[i]
            mujoco.mj_step(m, d)
            ref[i, k] = d.qpos

    def drive(q0, ctrl):
        def body(d, _):
            d = mjx.step(mx, d.replace(ctrl=ctrl))
            c = d._impl.contact
            hit = jnp.any((c.dist < 0) & jnp.any(c.geom == mjcf.CAR_GEOM, -1))
            return d, (d.qpos, hit)

        d = mjx.make_data(mx).replace(qpos=q0)
        return jax.lax.scan(body, d, None, length=steps)[1]

    qs, hits = jax.jit(jax.vmap(drive))(jnp.asarray(q, jnp.float32), jnp.asarray(u, jnp.float32))
    qs, hits = np.asarray(qs), np.asarray(hits)
    gaps = -(qs[0, :, :2] - b[:2]) @ n - b[4] - mjcf.CAR_HALF[0]
    assert hits[0].any()
    assert gaps.min() > -0.3 and abs(gaps[-1]) < 0.02
    assert hits.any(1).sum() >= 4  # most random drives crash
    np.testing.assert_allclose(qs[..., :2], ref[..., :2], atol=0.3)


def test_env_config_camera():
    xml = mjcf.build_mjcf(towns.get_town("town02"), EnvConfig(fov_deg=70.0, camera_height=2.0))
    m = mujoco.MjModel.from_xml_string(xml)
    assert m.cam_fovy[0] == pytest.approx(70.0)
    assert m.cam_pos[0][2] + mjcf.CAR_Z == pytest.approx(2.0)


def test_show_cli(tmp_path):
    from vanderer_jax import cli

    out = tmp_path / "t2.png"
    assert cli.main(["show", "town02", "--out", str(out), "--map-size", "200"]) == 0
    img = __import__("cv2").imread(str(out))
    assert img.shape == (200, 200, 3)
    out2 = tmp_path / "t2e.png"
    assert cli.main(["show", "town02", "--out", str(out2), "--map-size", "200", "--start-pose", "0",
                     "--size", "32"]) == 0
    assert __import__("cv2").imread(str(out2)).shape == (200, 408, 3)
    assert cli.main(["show", "town9", "--out", str(out)]) == 2
    assert cli.main(["show", "town02", "--out", str(out), "--pose", "1,2"]) == 2
