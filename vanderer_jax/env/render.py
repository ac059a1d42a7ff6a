"""Pure-JAX ray-cast renderer of a town: jit- and vmap-able, CPU and GPU.

Camera convention: a pinhole at ``cam_pos`` (3,) world metres with heading ``cam_yaw`` (radians,
counter-clockwise from +x), level (no pitch or roll). It looks along (cos yaw, sin yaw, 0); image
row 0 is the top, column 0 the left; square images of ``cfg.image_size`` pixels with vertical
(= horizontal) field of view ``cfg.fov_deg``. This matches MuJoCo camera "ego" of `mjcf`.

Per frame: the ``cfg.render_k`` boxes nearest to the camera (exact point-to-box distance) among
those that can lie in the horizontal view wedge are chosen with ``lax.top_k``; every pixel's ray is
slab-tested against them and against the ground plane z = 0 (x/y slabs once per image column and
box, since a level camera's column shares one horizontal direction; the z slab per pixel; the
nearest box by one fused integer min). Hits farther than ``cfg.far_clip`` are dropped (sky), so
culling is exact whenever at most ``render_k`` boxes of the wedge lie within the far clip.
Measured on the 2-core CPU: ~3 ms per 128x128 frame, single or batched (under ``jax.vmap`` the
frames run one after another, see `_batched`); ``cull=False`` (all 600 slots) ~0.2 s. On an H100
(jax 0.11.2): 0.30 ms single, 0.0037 ms per frame in a vmapped batch of 256 (town03). Shading: ground colour from the town's raster, facade patterns computed from the hit
point's box coordinates, Lambert sun, sky gradient, distance fog reaching the sky colour at
``cfg.fog_distance``.

``render_depth_ids`` returns the distance along each pixel's unit ray (metres; +inf where nothing
is hit within the far clip) and the MuJoCo geom id hit (`mjcf.GROUND_GEOM` for the ground,
``mjcf.BOX_GEOM_OFFSET + i`` for box i, -1 for sky), the same numbers as ``mujoco.mjx.ray`` gives
for those rays with the car body excluded.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import mjcf as _mjcf
from vanderer_jax.env import towns as _towns

GROUND_SIZE = int(math.ceil(600.0 / _towns.GROUND_RES))  # padded raster side (largest town)

SUN = np.array([0.45, 0.3, 0.84]) / np.linalg.norm([0.45, 0.3, 0.84])
SKY_HORIZON = np.array([0.80, 0.84, 0.88], np.float32)
SKY_ZENITH = np.array([0.36, 0.55, 0.84], np.float32)
FOG_RGB = SKY_HORIZON
AMBIENT, DIFFUSE = 0.5, 0.5
FLOOR_H = 4.0  # facade pattern: storey height (m)
CELL_W = 6.0  # facade pattern: window bay width (m), adjusted to fit a face exactly


class World(NamedTuple):
    """Everything the renderer needs about one town, padded to fixed shapes (jnp arrays)."""

    box_center: jax.Array  # (M, 3) float32
    box_half: jax.Array  # (M, 3) float32
    box_cos: jax.Array  # (M,) cos(yaw)
    box_sin: jax.Array  # (M,) sin(yaw)
    box_rgb: jax.Array  # (M, 3) float32 in [0, 1]
    box_pattern: jax.Array  # (M,) int32
    box_valid: jax.Array  # (M,) bool (False for padding)
    box_geom_id: jax.Array  # (M,) int32 MuJoCo geom id of each box
    ground: jax.Array  # (G, G, 3) uint8, row index grows with y
    ground_origin: jax.Array  # (2,) float32 world (x, y) of the corner of pixel (0, 0)
    ground_res: jax.Array  # () float32 metres per pixel
    ground_shape: jax.Array  # (2,) int32 rows, cols actually used by this town


def world_from_town(town: _towns.Town) -> World:
    """The padded `World` of a town; box i is MuJoCo geom `mjcf.BOX_GEOM_OFFSET + i`."""
    if not isinstance(town, _towns.Town):
        raise ValueError(f"world_from_town expects a towns.Town, got {type(town).__name__}")
    boxes, rgb, pattern, _, valid = _mjcf.padded_boxes(town)
    g = town.ground
    if g.shape[0] > GROUND_SIZE or g.shape[1] > GROUND_SIZE:
        raise ValueError(f"{town.name}: ground raster {g.shape} exceeds {GROUND_SIZE}")
    ground = np.empty((GROUND_SIZE, GROUND_SIZE, 3), np.uint8)
    ground[:] = _towns.C_GRASS
    ground[: g.shape[0], : g.shape[1]] = g
    M = boxes.shape[0]
    return World(
        box_center=jnp.asarray(boxes[:, :3]),
        box_half=jnp.asarray(boxes[:, 3:6]),
        box_cos=jnp.asarray(np.cos(boxes[:, 6])),
        box_sin=jnp.asarray(np.sin(boxes[:, 6])),
        box_rgb=jnp.asarray(rgb),
        box_pattern=jnp.asarray(pattern),
        box_valid=jnp.asarray(valid),
        box_geom_id=jnp.asarray(np.arange(M, dtype=np.int32) + _mjcf.BOX_GEOM_OFFSET),
        ground=jnp.asarray(ground),
        ground_origin=jnp.asarray(np.asarray(town.ground_origin, np.float32)),
        ground_res=jnp.asarray(np.float32(town.ground_res)),
        ground_shape=jnp.asarray(np.array(g.shape[:2], np.int32)),
    )


def camera_rays(cfg: EnvConfig) -> np.ndarray:
    """Unit ray directions (S*S, 3) in the camera frame (x forward, y left, z up), row-major."""
    S = cfg.image_size
    tan = math.tan(math.radians(cfg.fov_deg) / 2)
    c = (np.arange(S) + 0.5) / S * 2 - 1
    u = np.broadcast_to(c[None, :], (S, S)) * tan  # right
    v = np.broadcast_to(-c[:, None], (S, S)) * tan  # up (row 0 = top)
    d = np.stack([np.ones_like(u), -u, v], -1).reshape(-1, 3)
    return (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float32)


def _select(world: World, cam_pos, cam_yaw, cfg: EnvConfig, cull: bool):
    """Indices (K,) of the boxes to test and their validity (K,)."""
    M = world.box_center.shape[0]
    if not cull:
        return jnp.arange(M), world.box_valid
    K = min(int(cfg.render_k), M)
    rel = cam_pos[None, :] - world.box_center  # box centre -> camera
    lx = world.box_cos * rel[:, 0] + world.box_sin * rel[:, 1]
    ly = -world.box_sin * rel[:, 0] + world.box_cos * rel[:, 1]
    q = jnp.maximum(jnp.abs(jnp.stack([lx, ly, rel[:, 2]], -1)) - world.box_half, 0.0)
    dist = jnp.sqrt(jnp.sum(q * q, -1))
    # horizontal view wedge, dilated by each box's bounding circle (conservative)
    theta = math.radians(cfg.fov_deg) / 2
    w = -rel[:, :2]
    fx = jnp.cos(cam_yaw) * w[:, 0] + jnp.sin(cam_yaw) * w[:, 1]
    fl = -jnp.sin(cam_yaw) * w[:, 0] + jnp.cos(cam_yaw) * w[:, 1]
    r = jnp.hypot(world.box_half[:, 0], world.box_half[:, 1])
    in_view = -fx * math.sin(theta) + jnp.abs(fl) * math.cos(theta) <= r + 1e-3
    ok = world.box_valid & in_view & (dist < cfg.far_clip)
    score = jnp.where(ok, dist, jnp.inf)
    _, idx = jax.lax.top_k(-score, K)
    return idx, ok[idx]


def _column_geometry(cfg: EnvConfig):
    """Per image column: camera-frame horizontal direction (S, 2), unit; per pixel: slope (S*S,)
    of the ray (rise per metre of horizontal travel) and the ray length per horizontal metre."""
    S = cfg.image_size
    tan = math.tan(math.radians(cfg.fov_deg) / 2)
    c = (np.arange(S) + 0.5) / S * 2 - 1
    u = c * tan  # right, per column
    v = -c * tan  # up, per row (row 0 = top)
    hn = np.sqrt(1.0 + u * u)
    hdir = np.stack([1.0 / hn, -u / hn], 1)  # (S, 2): forward, left
    slope = (v[:, None] / hn[None, :]).reshape(-1)  # (S*S,) row-major
    stretch = np.sqrt(1.0 + slope * slope)
    return hdir.astype(np.float32), slope.astype(np.float32), stretch.astype(np.float32)


def _trace(world: World, cam_pos, cam_yaw, cfg: EnvConfig, cull: bool):
    """Nearest hit per ray: t (P,), box slot (P,) into world arrays, is_box (P,), ray dirs.

    Every box stands upright (yaw only) and the camera is level, so the rays of one image column
    share their horizontal direction: the x/y slabs are solved once per (column, box) and each
    pixel only intersects that horizontal interval with its z slab (no divisions per pixel-box).
    Distances are measured along the ground ("horizontal metres") and converted at the end.
    """
    S = cfg.image_size
    hdir, slope, stretch = _column_geometry(cfg)
    cy, sy = jnp.cos(cam_yaw), jnp.sin(cam_yaw)
    hx = cy * hdir[:, 0] - sy * hdir[:, 1]  # (S,) world horizontal direction per column
    hy = sy * hdir[:, 0] + cy * hdir[:, 1]
    idx, ok = _select(world, cam_pos, cam_yaw, cfg, cull)
    c, s = world.box_cos[idx], world.box_sin[idx]
    h = world.box_half[idx]
    ctr = world.box_center[idx]
    rx, ry = cam_pos[0] - ctr[:, 0], cam_pos[1] - ctr[:, 1]
    ox = c * rx + s * ry  # camera in each box frame (K,)
    oy = -s * rx + c * ry

    def inv(v):
        return 1.0 / jnp.where(jnp.abs(v) < 1e-12, jnp.where(v < 0, -1e-12, 1e-12), v)

    # horizontal slabs per (column, box)
    ldx = c[None, :] * hx[:, None] + s[None, :] * hy[:, None]  # (S, K)
    ldy = -s[None, :] * hx[:, None] + c[None, :] * hy[:, None]
    ix, iy = inv(ldx), inv(ldy)
    ax, bx = (-h[:, 0] - ox) * ix, (h[:, 0] - ox) * ix
    ay, by = (-h[:, 1] - oy) * iy, (h[:, 1] - oy) * iy
    hn = jnp.maximum(jnp.minimum(ax, bx), jnp.minimum(ay, by))  # (S, K)
    hf = jnp.minimum(jnp.maximum(ax, bx), jnp.maximum(ay, by))
    hf = jnp.where(ok[None, :], hf, -jnp.inf)  # unselected slots never hit
    # vertical slab per (pixel, box): z(s) = cam_z + slope * s
    im = jnp.asarray(inv(jnp.asarray(slope))).reshape(S, S)  # (rows, cols)
    z0 = ctr[:, 2] - h[:, 2] - cam_pos[2]  # (K,)
    z1 = ctr[:, 2] + h[:, 2] - cam_pos[2]
    a = z0[None, None, :] * im[:, :, None]  # (S, S, K)
    b = z1[None, None, :] * im[:, :, None]
    near = jnp.maximum(hn[None, :, :], jnp.minimum(a, b))
    far = jnp.minimum(hf[None, :, :], jnp.maximum(a, b))
    sb = jnp.where((near <= far) & (near > 0.0), near, jnp.inf)
    # Nearest slot per pixel in ONE fused integer min-reduce: positive floats order like their
    # bit patterns, so the slot index goes into the low mantissa bits. (XLA:CPU's variadic
    # argmin is ~10x slower, and min-then-compare must keep the (pixels, K) array in memory,
    # which made batches memory-bound.) The distance is then recomputed exactly for that slot.
    K = sb.shape[-1]
    nbits = max(1, int(math.ceil(math.log2(K))))
    low = (1 << nbits) - 1
    packed = (jax.lax.bitcast_convert_type(sb, jnp.int32) & ~low) | jnp.arange(K, dtype=jnp.int32)
    best = jnp.min(packed, axis=-1).reshape(-1)  # (P,)
    k = best & low
    col = jnp.broadcast_to(jnp.arange(S)[None, :], (S, S)).reshape(-1)
    a_k = z0[k] * im.reshape(-1)
    b_k = z1[k] * im.reshape(-1)
    near_k = jnp.maximum(hn[col, k], jnp.minimum(a_k, b_k))
    far_k = jnp.minimum(hf[col, k], jnp.maximum(a_k, b_k))
    sbox = jnp.where((near_k <= far_k) & (near_k > 0.0), near_k, jnp.inf)
    sl = jnp.asarray(slope)
    sg = jnp.where(sl < 0, -cam_pos[2] / jnp.where(sl < 0, sl, -1.0), jnp.inf)
    is_box = sbox < sg
    t_hit = jnp.minimum(sbox, sg) * jnp.asarray(stretch)
    t_hit = jnp.where(t_hit < cfg.far_clip, t_hit, jnp.inf)
    # unit ray directions (P,), row-major
    st = jnp.asarray(stretch)
    dx = jnp.broadcast_to(hx[None, :], (S, S)).reshape(-1) / st
    dy = jnp.broadcast_to(hy[None, :], (S, S)).reshape(-1) / st
    dz = sl / st
    return t_hit, idx[k], is_box, (dx, dy, dz)


def _check(world, cam_pos, cam_yaw, cfg):
    if not isinstance(world, World):
        raise ValueError(f"expected a render.World, got {type(world).__name__}")
    if not isinstance(cfg, EnvConfig):
        raise ValueError(f"cfg must be an EnvConfig, got {type(cfg).__name__}")
    if jnp.shape(cam_pos) != (3,):
        raise ValueError(f"cam_pos must have shape (3,), got {jnp.shape(cam_pos)} (vmap for batches)")
    if jnp.shape(cam_yaw) != ():
        raise ValueError(f"cam_yaw must be a scalar, got shape {jnp.shape(cam_yaw)} (vmap for batches)")
    return jnp.asarray(cam_pos, jnp.float32), jnp.asarray(cam_yaw, jnp.float32)


def render_depth_ids(world: World, cam_pos, cam_yaw, cfg: EnvConfig, cull: bool = True):
    """(depth (S, S) float32 metres along the unit ray, +inf for none; geom_id (S, S) int32, -1
    for sky). cull=False tests every box (slow, exact, for checks)."""
    cam_pos, cam_yaw = _check(world, cam_pos, cam_yaw, cfg)
    return _batched(_depth_ids_impl, cfg, bool(cull))(world, cam_pos, cam_yaw)


def _depth_ids_impl(world, cam_pos, cam_yaw, cfg, cull):
    S = cfg.image_size
    t, slot, is_box, _ = _trace(world, cam_pos, cam_yaw, cfg, cull)
    gid = jnp.where(is_box, world.box_geom_id[slot], _mjcf.GROUND_GEOM)
    gid = jnp.where(jnp.isfinite(t), gid, -1).astype(jnp.int32)
    return t.reshape(S, S), gid.reshape(S, S)


def sequential_batches(cfg: EnvConfig) -> bool:
    """Whether a vmapped batch is rendered frame by frame rather than as one wide array
    (`EnvConfig.batch_render`; "auto": frame by frame on the CPU backend, where it is faster)."""
    if cfg.batch_render == "auto":
        return jax.default_backend() == "cpu"
    return cfg.batch_render == "sequential"


@functools.lru_cache(maxsize=None)
def _batched(impl, cfg: EnvConfig, cull: bool):
    """`impl` for one camera, with a vmap rule: under `jax.vmap` (brax's VmapWrapper, a batch of
    poses) it renders the frames one after another with `lax.map` on CPU, where a frame's
    (pixels x boxes) work stays in cache (measured 3 ms/frame against 14 ms/frame for a plain
    vmap of 16 on this 2-core CPU); on GPU/TPU it is a plain vmap."""

    def one(world, cam_pos, cam_yaw):
        return impl(world, cam_pos, cam_yaw, cfg, cull)

    f = jax.custom_batching.custom_vmap(one)

    @f.def_vmap
    def rule(axis_size, in_batched, world, cam_pos, cam_yaw):
        args = (world, cam_pos, cam_yaw)
        leaves, tree = jax.tree.flatten(args)
        flags = jax.tree.leaves(in_batched)
        if not sequential_batches(cfg):
            axes = jax.tree.unflatten(tree, [0 if b else None for b in flags])
            out = jax.vmap(one, in_axes=tuple(axes))(*args)
        else:
            batched = [x for x, b in zip(leaves, flags) if b]

            def step(xs):
                it = iter(xs)
                full = [next(it) if b else x for x, b in zip(leaves, flags)]
                # `one`, not `f`: a custom_vmap call here would capture the unbatched leaves of
                # this trace as constants, which JAX rejects when the rule runs inside a vmapped
                # lax.cond (an outer vmap of this body is then a plain vmap)
                return one(*jax.tree.unflatten(tree, full))

            out = jax.lax.map(step, batched)
        return out, jax.tree.map(lambda _: True, out)

    return f


def _frac(x):
    return x - jnp.floor(x)


def _facade(rgb, pattern, u, width, z, top):
    """Facade colour (P, 3) from face coordinates: u in [0, width] along the face, z height."""
    n = jnp.maximum(jnp.round(width / CELL_W), 1.0)
    fu = _frac(u / (width / n))
    fv = _frac(z / FLOOR_H)
    storey = jnp.floor(z / FLOOR_H)
    below_top = z < top - 1.0
    glass = 0.25 * rgb + jnp.array([0.10, 0.14, 0.22])
    light = jnp.minimum(rgb * 1.25 + 0.08, 1.0)
    contrast = 0.15 + 0.7 * (1.0 - rgb)
    inner_u = (u > 1.0) & (u < width - 1.0)
    win = (fu > 0.2) & (fu < 0.8) & (fv > 0.3) & (fv < 0.85) & (z > FLOOR_H) & below_top
    ribbon = (fv > 0.35) & (fv < 0.85) & inner_u & (z > 1.0) & below_top
    column = (fu > 0.25) & (fu < 0.75) & (z > 1.0) & below_top
    shop = z < 3.5
    panel = jnp.mod(jnp.floor(u / (width / n)) + storey, 2.0) > 0.5
    p = pattern[:, None]
    out = rgb
    out = jnp.where((p == _towns.PATTERN_WINDOWS) & win[:, None], glass, out)
    out = jnp.where((p == _towns.PATTERN_RIBBONS) & ribbon[:, None], glass, out)
    out = jnp.where((p == _towns.PATTERN_COLUMNS) & column[:, None], glass, out)
    out = jnp.where((p == _towns.PATTERN_STOREFRONT) & shop[:, None], contrast, out)
    out = jnp.where((p == _towns.PATTERN_PANELS) & panel[:, None], light, out)
    return out


def render_rgb(world: World, cam_pos, cam_yaw, cfg: EnvConfig, cull: bool = True):
    """uint8 (S, S, 3) RGB view from cam_pos (3,) with heading cam_yaw (see module docstring)."""
    cam_pos, cam_yaw = _check(world, cam_pos, cam_yaw, cfg)
    return _batched(_rgb_impl, cfg, bool(cull))(world, cam_pos, cam_yaw)


def _rgb_impl(world, cam_pos, cam_yaw, cfg, cull):
    S = cfg.image_size
    t, slot, is_box, (dx, dy, dz) = _trace(world, cam_pos, cam_yaw, cfg, cull)
    # keep XLA from fusing (and so recomputing) the ray-box reduction into every shading op
    t, slot, is_box = jax.lax.optimization_barrier((t, slot, is_box))
    tf = jnp.where(jnp.isfinite(t), t, 0.0)
    px = cam_pos[0] + tf * dx
    py = cam_pos[1] + tf * dy
    pz = cam_pos[2] + tf * dz

    # boxes: local hit point -> face, normal, facade coordinates
    c, s = world.box_cos[slot], world.box_sin[slot]
    h = world.box_half[slot]
    ctr = world.box_center[slot]
    rx, ry = px - ctr[:, 0], py - ctr[:, 1]
    lx = c * rx + s * ry
    ly = -s * rx + c * ry
    lz = pz - ctr[:, 2]
    rel = jnp.stack([jnp.abs(lx) / h[:, 0], jnp.abs(ly) / h[:, 1], jnp.abs(lz) / h[:, 2]], -1)
    axis = jnp.argmax(rel, -1)
    sx, sy = jnp.sign(lx), jnp.sign(ly)
    # world normal of the face
    nx = jnp.where(axis == 0, sx * c, jnp.where(axis == 1, -sy * s, 0.0))
    ny = jnp.where(axis == 0, sx * s, jnp.where(axis == 1, sy * c, 0.0))
    nz = jnp.where(axis == 2, jnp.sign(lz), 0.0)
    # along-face coordinate, running left to right when facing the face
    u = jnp.where(axis == 0, sx * ly + h[:, 1], -sy * lx + h[:, 0])
    width = jnp.where(axis == 0, 2 * h[:, 1], 2 * h[:, 0])
    zb = pz - (ctr[:, 2] - h[:, 2])  # height above the box's base
    rgb = world.box_rgb[slot]
    col_side = _facade(rgb, world.box_pattern[slot], u, width, zb, 2 * h[:, 2])
    roof = jnp.where((h[:, 2] > 0.5)[:, None], 0.72 * rgb + 0.06, rgb)  # low slabs keep their colour
    col_box = jnp.where((axis == 2)[:, None], roof, col_side)
    lam = jnp.maximum(nx * SUN[0] + ny * SUN[1] + nz * SUN[2], 0.0)
    col_box = col_box * (AMBIENT + DIFFUSE * lam)[:, None]

    # ground raster, bilinear (pixel centres at half-integers)
    fi = (py - world.ground_origin[1]) / world.ground_res - 0.5
    fj = (px - world.ground_origin[0]) / world.ground_res - 0.5
    i0, j0 = jnp.floor(fi), jnp.floor(fj)
    wi, wj = (fi - i0)[:, None], (fj - j0)[:, None]
    i0, j0 = i0.astype(jnp.int32), j0.astype(jnp.int32)
    hi, hj = world.ground_shape[0] - 1, world.ground_shape[1] - 1

    def tex(i, j):
        return world.ground[jnp.clip(i, 0, hi), jnp.clip(j, 0, hj)].astype(jnp.float32)

    col_g = ((tex(i0, j0) * (1 - wj) + tex(i0, j0 + 1) * wj) * (1 - wi)
             + (tex(i0 + 1, j0) * (1 - wj) + tex(i0 + 1, j0 + 1) * wj) * wi) / 255.0
    col_g = col_g * (AMBIENT + DIFFUSE * SUN[2])

    # sky gradient by elevation
    e = jnp.clip(dz / 0.6, 0.0, 1.0)[:, None]
    sky = SKY_HORIZON * (1 - e) + SKY_ZENITH * e

    col = jnp.where(is_box[:, None], col_box, col_g)
    f = jnp.clip(tf / cfg.fog_distance, 0.0, 1.0)
    f = (f * f)[:, None]  # quadratic: clear up to ~40 m, sky-coloured at fog_distance
    col = col * (1 - f) + FOG_RGB * f
    col = jnp.where(jnp.isfinite(t)[:, None], col, sky)
    img = jnp.round(jnp.clip(col, 0.0, 1.0) * 255.0).astype(jnp.uint8)
    return img.reshape(S, S, 3)


def camera_from_pose(pose, cfg: EnvConfig):
    """(cam_pos (3,), cam_yaw) of camera "ego" for a car pose [x, y, yaw] (jax-traceable)."""
    pose = jnp.asarray(pose, jnp.float32)
    return _mjcf.camera_pose(pose[..., 0], pose[..., 1], pose[..., 2], cfg)


def render_pose(world: World, pose, cfg: EnvConfig):
    """uint8 (S, S, 3) ego view of a car at pose [x, y, yaw]."""
    cam_pos, cam_yaw = camera_from_pose(pose, cfg)
    return render_rgb(world, cam_pos, cam_yaw, cfg)
