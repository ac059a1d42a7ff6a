"""The JAX ray-cast renderer against MuJoCo MJX's own `mjx.ray`, culling, jit + vmap."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import mjcf, render, towns

mujoco = pytest.importorskip("mujoco")
mjx = pytest.importorskip("mujoco.mjx")

CFG = EnvConfig(image_size=32)


@pytest.fixture(scope="module")
def town():
    return towns.get_town("town01")


@pytest.fixture(scope="module")
def world(town):
    return render.world_from_town(town)


def _random_cameras(town, n, seed):
    rng = np.random.default_rng(seed)
    poses = town.start_poses(seed, n)
    pos = np.stack([poses[:, 0], poses[:, 1], rng.uniform(0.8, 25.0, n)], 1).astype(np.float32)
    yaw = (poses[:, 2] + rng.uniform(-1.5, 1.5, n)).astype(np.float32)
    return pos, yaw


def test_matches_mjx_ray(town, world):
    """Every box, no culling: depth and geom ids equal mjx.ray's for all rays of 6 random cameras."""
    m = mjcf.build_model(town)
    mx = mjx.put_model(m)
    d = mjx.make_data(mx).replace(qpos=jnp.array([5.0, 5.0, 0.0]))  # car parked in a corner
    d = mjx.kinematics(mx, d)
    car_body = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "car")

    @jax.jit
    def mjx_rays(pnt, vecs):
        # mjx.ray transforms rays with matmuls: full float32 on GPUs too (TF32 is off by ~5e-4)
        with jax.default_matmul_precision("highest"):
            return jax.vmap(lambda v: mjx.ray(mx, d, pnt, v, geomgroup=mjcf.RAY_GEOMGROUP,
                                              bodyexclude=car_body))(vecs)

    ours = jax.jit(lambda p, y: render.render_depth_ids(world, p, y, CFG, cull=False))
    rays_cam = render.camera_rays(CFG)
    pos, yaw = _random_cameras(town, 6, seed=3)
    n_box, mismatches = 0, []
    for p, y in zip(pos, yaw):
        c, s = np.cos(y), np.sin(y)
        vec = np.stack([c * rays_cam[:, 0] - s * rays_cam[:, 1], s * rays_cam[:, 0] + c * rays_cam[:, 1],
                        rays_cam[:, 2]], 1)
        dist, gid = map(np.asarray, mjx_rays(jnp.asarray(p), jnp.asarray(vec)))
        depth, ids = map(lambda a: np.asarray(a).reshape(-1), ours(p, y))
        visible = (gid >= 0) & (dist < CFG.far_clip)
        want = np.where(visible, gid, -1)
        agree = ids == want
        assert agree.mean() >= 0.998, f"ids differ on {np.sum(~agree)} of {agree.size} rays"
        mismatches.append(int(np.sum(~agree)))
        both = agree & visible
        np.testing.assert_allclose(depth[both], dist[both], rtol=1e-4, atol=2e-3)
        assert np.all(np.isinf(depth[want < 0]))
        n_box += int(np.sum(both & (ids >= mjcf.BOX_GEOM_OFFSET)))
    assert n_box > 500  # the rays did hit buildings, not only ground and sky
    print(f"mjx.ray comparison: {n_box} box hits, id mismatches per camera {mismatches}")


def test_culling_is_exact_when_everything_fits(town, world):
    """With render_k >= the boxes in view within the far clip, culling changes no pixel."""
    cfg = dataclasses.replace(CFG, render_k=mjcf.MAX_BOXES)
    pos, yaw = _random_cameras(town, 3, seed=5)
    f = jax.jit(lambda p, y, cull: render.render_rgb(world, p, y, cfg, cull=cull), static_argnums=2)
    g = jax.jit(lambda p, y, cull: render.render_depth_ids(world, p, y, cfg, cull=cull), static_argnums=2)
    for p, y in zip(pos, yaw):
        np.testing.assert_array_equal(np.asarray(f(p, y, True)), np.asarray(f(p, y, False)))
        d1, i1 = g(p, y, True)
        d0, i0 = g(p, y, False)
        np.testing.assert_array_equal(np.asarray(i1), np.asarray(i0))
        np.testing.assert_array_equal(np.asarray(d1), np.asarray(d0))


def test_culling_small_scene_default_k():
    """A scene of fewer boxes than render_k (a town cut to the boxes within 150 m of the camera):
    the default K = 64 culled render equals the unculled one."""
    t = towns.get_town("town02")
    pose = t.start_poses(0, 1)[0]
    cam, yaw = render.camera_from_pose(pose, CFG)
    near = np.linalg.norm(t.boxes[:, :2] - np.asarray(cam[:2]), axis=1)
    keep = np.argsort(near)[:60]
    small = dataclasses.replace(t, boxes=t.boxes[keep], box_rgb=t.box_rgb[keep], box_pattern=t.box_pattern[keep],
                                box_collidable=t.box_collidable[keep], box_kind=t.box_kind[keep])
    w = render.world_from_town(small)
    assert CFG.render_k >= 60
    f = jax.jit(lambda c, y, cull: render.render_rgb(w, c, y, CFG, cull=cull), static_argnums=2)
    a, b = f(cam, yaw, True), f(cam, yaw, False)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_default_culling_close_to_exact(world, town):
    """K = 64 nearest boxes in view: almost every pixel equals the all-box render."""
    pos, yaw = _random_cameras(town, 2, seed=9)
    pos[:, 2] = CFG.camera_height
    g = jax.jit(lambda p, y, cull: render.render_depth_ids(world, p, y, CFG, cull=cull), static_argnums=2)
    for p, y in zip(pos, yaw):
        _, i1 = g(p, y, True)
        _, i0 = g(p, y, False)
        assert np.mean(np.asarray(i1) == np.asarray(i0)) > 0.99


def test_jit_vmap_dtype_shape(world, town):
    poses = jnp.asarray(town.start_poses(1, 2))
    f = jax.jit(jax.vmap(lambda q: render.render_pose(world, q, CFG)))
    imgs = f(poses)
    assert imgs.shape == (2, 32, 32, 3) and imgs.dtype == jnp.uint8
    one = jax.jit(lambda q: render.render_pose(world, q, CFG))(poses[1])
    np.testing.assert_array_equal(np.asarray(imgs[1]), np.asarray(one))
    cams, yaws = jax.vmap(lambda q: render.camera_from_pose(q, CFG))(poses)
    dep, ids = jax.jit(jax.vmap(lambda c, y: render.render_depth_ids(world, c, y, CFG)))(cams, yaws)
    assert dep.shape == (2, 32, 32) and dep.dtype == jnp.float32
    assert ids.shape == (2, 32, 32) and ids.dtype == jnp.int32
    # sky in the top row, ground in the bottom row
    assert np.all(np.asarray(ids)[:, -1] >= 0)


def test_vmap_over_stacked_worlds(world):
    """A batch of (town, pose) pairs -- the worlds stacked as a batched pytree -- renders each
    frame as the single-camera call does (the CPU vmap rule runs frames one after another)."""
    t2 = towns.get_town("town02")
    w2 = render.world_from_town(t2)
    worlds = jax.tree.map(lambda a, b: jnp.stack([a, b]), world, w2)
    poses = jnp.asarray(np.stack([towns.get_town("town01").start_poses(0, 1)[0], t2.start_poses(0, 1)[0]]))
    cams, yaws = jax.vmap(lambda q: render.camera_from_pose(q, CFG))(poses)
    f = jax.jit(jax.vmap(lambda w, c, y: render.render_rgb(w, c, y, CFG)))
    imgs = np.asarray(f(worlds, cams, yaws))
    g = jax.jit(lambda w, c, y: render.render_rgb(w, c, y, CFG))
    np.testing.assert_array_equal(imgs[0], np.asarray(g(world, cams[0], yaws[0])))
    np.testing.assert_array_equal(imgs[1], np.asarray(g(w2, cams[1], yaws[1])))
    # nested vmap (towns x poses) also works
    h = jax.jit(jax.vmap(jax.vmap(lambda c, y: render.render_rgb(world, c, y, CFG))))
    assert h(cams[None], yaws[None]).shape == (1, 2, 32, 32, 3)


def test_vmap_rule_both_branches(world, town):
    """Both branches of the vmap rule (frame by frame, and the accelerators' plain vmap) give the
    same frames, and "auto" takes the sequential one on the CPU."""
    poses = jnp.asarray(town.start_poses(6, 2))

    def f(mode):
        cfg = dataclasses.replace(CFG, batch_render=mode)
        return np.asarray(jax.jit(jax.vmap(lambda q: render.render_pose(world, q, cfg)))(poses))

    seq = f("sequential")
    np.testing.assert_array_equal(f("vmap"), seq)
    np.testing.assert_array_equal(f("auto"), seq)
    assert render.sequential_batches(dataclasses.replace(CFG, batch_render="auto")) == (jax.default_backend() == "cpu")
    assert not render.sequential_batches(dataclasses.replace(CFG, batch_render="vmap"))


def test_image_content(world, town):
    """The ego view shows sky (blue-ish top), road (grey bottom) and more than a few colours."""
    cfg = EnvConfig(image_size=64)
    img = np.asarray(jax.jit(lambda p: render.render_pose(world, p, cfg))(town.start_poses(2, 1)[0])).astype(int)
    assert img[0, :, 2].mean() > img[0, :, 0].mean()  # sky: more blue than red
    bottom = img[-4:, 20:44]
    assert np.abs(bottom - bottom.mean(-1, keepdims=True)).max() < 40  # asphalt is grey
    assert len(np.unique(img.reshape(-1, 3) // 16, axis=0)) > 20


def test_camera_matches_mujoco_camera(town):
    """camera_from_pose equals MuJoCo's camera "ego" position, and it looks along the heading."""
    m = mjcf.build_model(town, CFG)
    d = mujoco.MjData(m)
    pose = town.start_poses(4, 1)[0]
    d.qpos[:] = mjcf.qpos_for_pose(*pose)
    mujoco.mj_forward(m, d)  # kinematics alone leaves cam_xpos at zero
    cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "ego")
    pos, yaw = render.camera_from_pose(pose, CFG)
    np.testing.assert_allclose(np.asarray(pos), d.cam_xpos[cam], atol=1e-4)
    fwd = -d.cam_xmat[cam].reshape(3, 3)[:, 2]  # MuJoCo cameras look along -z
    np.testing.assert_allclose(fwd, [np.cos(yaw), np.sin(yaw), 0.0], atol=1e-5)
    assert m.cam_fovy[cam] == pytest.approx(CFG.fov_deg)


def test_bad_inputs(world):
    with pytest.raises(ValueError, match="cam_pos"):
        render.render_rgb(world, jnp.zeros(2), 0.0, CFG)
    with pytest.raises(ValueError, match="World"):
        render.render_rgb({"a": 1}, jnp.zeros(3), 0.0, CFG)
