"""MJCF for a town: a ground plane, the town's static boxes (padded to one count) and the car.

Geom ids are the same in every town (one jit compile serves all of them):

- ``GROUND_GEOM = 0``: the ground plane z = 0 (infinite, no collisions);
- ``BOX_GEOM_OFFSET + i`` for i < ``MAX_BOXES``: static box i of ``town.boxes`` (geom group 0,
  visual only: these are what `render` and ``mjx.ray`` see); slots beyond the town's own boxes
  hold dummy boxes 100 m under the ground;
- ``COLLIDER_GEOM_OFFSET + j`` for j < ``MAX_COLLIDERS``: collision proxy j of
  ``town.collision_boxes`` (geom group 3, invisible, contype=0 conaffinity=1; padding slots
  collide with nothing). A proxy has its box's footprint and spans z in [-1, 3] m; long sidewalk
  slabs are split into <= 16 m pieces. Why: MJX's broadphase (``max_geom_pairs``) keeps the pairs
  whose bounding spheres are nearest, and a 100 m slab or a 40 m tower has a bounding sphere that
  is "near" everything, which crowded out the building actually hit (measured: the car drove
  1.3 m into a building). Proxies taller than the car also make every box-box contact normal
  horizontal (a 0.15 m curb overlapping the car's bottom could otherwise push along z);
- ``CAR_BOX_GEOM = MAX_GEOMS - 2``: "car_geom", the car's 4.2 x 1.8 x 1.5 m box (group 1; its
  shape for footprint tests and viewers, no contacts, no mass);
- ``CAR_GEOM = MAX_GEOMS - 1``: "car_collider", what collides (group 1): a horizontal capsule
  along the car's x axis, 4.2 m long, radius 0.9 m (footprint: a 4.2 x 1.8 m stadium inside the
  box). Not the box: MJX's box-box test catches the corner of a (slightly yawed) box car on the
  seam between two proxies of one curb and stops a car that slides along it, where MuJoCo C
  slides on (measured: 5.7 m apart after 3 s). With the capsule, 24 random crash drives per town
  agree with MuJoCo C to <= 0.17 m. "In collision" from MJX contacts:
  ``any((c.dist < 0) & any(c.geom == CAR_GEOM, -1))``.

The car is a body "car" at height ``CAR_Z`` whose frame is never rotated; joints, in this order:
slide "car_x" (world x), slide "car_y" (world y), hinge "car_yaw" (about z), so ``qpos = [x, y,
yaw]`` is the car's pose in the world. Three velocity actuators "act_vx", "act_vy", "act_wz" take
WORLD-frame velocities (m/s, m/s) and the yaw rate (rad/s) as controls (each step removes 80 %
of the velocity error; integrator Euler, see `_TRACK`). Gravity is off and z is
fixed (a planar car). Static collidable boxes have contype=0 conaffinity=1, the car contype=1
conaffinity=0, so only car-proxy pairs are ever tested. Ray casts that should match the renderer
use ``geomgroup=RAY_GEOMGROUP`` (group 0 only). Camera "ego" rides on the car
``CAMERA_FORWARD`` m ahead of its centre at ``cfg.camera_height`` above the ground, looking along
the car's heading (+x at yaw), fovy = ``cfg.fov_deg``.
"""

from __future__ import annotations

import numpy as np

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import towns as _towns

MAX_BOXES = _towns.MAX_TOWN_BOXES  # static (visual) box slots in every model
MAX_COLLIDERS = _towns.MAX_COLLIDERS  # collision-proxy slots in every model
GROUND_GEOM = 0
BOX_GEOM_OFFSET = 1
COLLIDER_GEOM_OFFSET = BOX_GEOM_OFFSET + MAX_BOXES
MAX_GEOMS = 1 + MAX_BOXES + MAX_COLLIDERS + 2  # ground, boxes, proxies, car box + capsule: ngeom of every town
CAR_BOX_GEOM = MAX_GEOMS - 2  # "car_geom": the car's 4.2 x 1.8 x 1.5 m box (shape only, no contacts)
CAR_GEOM = MAX_GEOMS - 1  # "car_collider": the capsule that collides (the car's geom in contacts)
RAY_GEOMGROUP = (1, 0, 0, 0, 0, 0)  # mjx.ray / mj_ray mask: ground and boxes, not car or proxies
MAX_GEOM_PAIRS = 8  # MJX broadphase: narrowphase runs on the 8 nearest car-proxy pairs

CAR_HALF = (2.1, 0.9, 0.75)  # 4.2 x 1.8 x 1.5 m: the car's bounding box
CAR_RADIUS = CAR_HALF[1]  # the collision geom is a capsule along x: a 4.2 x 1.8 m stadium footprint
CAR_Z = CAR_HALF[2]  # the car body's (fixed) height: its box stands on the ground
CAR_MASS = 1200.0
CAMERA_FORWARD = 1.0  # metres ahead of the car's centre
PAD_Z = -100.0  # dummy boxes live here, under the ground where no ray can reach them

TIMESTEP = 0.05
# Velocity-actuator gains: each step removes 80 % of the speed error (explicit Euler is stable
# below 2.0). We integrate with Euler, not implicitfast: implicitfast folds the actuators' kv
# into the mass matrix and so also divides the CONTACT forces by (1 + dt kv / m); with a stiff
# servo the car then sinks ~0.5 m into a wall and bounces (measured), with Euler it stops within
# ~4 cm at 5 m/s and rests in contact.
_TRACK = 0.8
KV_LINEAR = _TRACK * CAR_MASS / TIMESTEP
# inertia of a solid 4.2 x 1.8 x 1.5 m box of CAR_MASS (given explicitly, not from the capsule)
_INERTIA = tuple(CAR_MASS * (a * a + b * b) / 3.0 for a, b in
                 ((CAR_HALF[1], CAR_HALF[2]), (CAR_HALF[0], CAR_HALF[2]), (CAR_HALF[0], CAR_HALF[1])))
_IZZ = _INERTIA[2]
KV_YAW = _TRACK * _IZZ / TIMESTEP


def _f(x: float) -> str:
    return f"{float(x):.9g}"  # float32 round-trips exactly


def padded_boxes(town: _towns.Town):
    """The town's boxes padded to MAX_BOXES: (boxes (M, 7), rgb (M, 3), pattern (M,), collidable
    (M,), valid (M,)) as numpy arrays; pads sit at z = PAD_Z, tiny, non-colliding, invalid."""
    B = town.num_boxes
    if B > MAX_BOXES:
        raise ValueError(f"{town.name} has {B} boxes, more than MAX_BOXES={MAX_BOXES}")
    M = MAX_BOXES
    boxes = np.zeros((M, 7), np.float32)
    boxes[:, 2] = PAD_Z
    boxes[:, 3:6] = 0.05
    boxes[:B] = town.boxes
    rgb = np.full((M, 3), 0.5, np.float32)
    rgb[:B] = town.box_rgb
    pattern = np.zeros(M, np.int32)
    pattern[:B] = town.box_pattern
    collidable = np.zeros(M, bool)
    collidable[:B] = town.box_collidable
    valid = np.zeros(M, bool)
    valid[:B] = True
    return boxes, rgb, pattern, collidable, valid


def padded_colliders(town: _towns.Town) -> np.ndarray:
    """The town's collision proxies (MAX_COLLIDERS, 7), padded with tiny boxes at z = PAD_Z."""
    C = len(town.collision_boxes)
    if C > MAX_COLLIDERS:
        raise ValueError(f"{town.name} has {C} collision proxies, more than MAX_COLLIDERS={MAX_COLLIDERS}")
    out = np.zeros((MAX_COLLIDERS, 7), np.float32)
    out[:, 2] = PAD_Z
    out[:, 3:6] = 0.05
    out[:C] = town.collision_boxes
    return out


def build_mjcf(town: _towns.Town, cfg: EnvConfig | None = None) -> str:
    """The MJCF (XML string) of `town` with the car; see the module docstring for the layout."""
    if not isinstance(town, _towns.Town):
        raise ValueError(f"build_mjcf expects a towns.Town, got {type(town).__name__}")
    cfg = cfg or EnvConfig()
    boxes, rgb, _, _, _ = padded_boxes(town)
    coll = padded_colliders(town)
    lines = [
        f'<mujoco model="vanderer_{town.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{_f(cfg.sim_dt)}" integrator="Euler" gravity="0 0 0"/>',
        '  <size memory="8M"/>',
        f'  <custom><numeric name="max_geom_pairs" data="{MAX_GEOM_PAIRS}"/></custom>',
        '  <asset><material name="town" rgba="1 1 1 1"/></asset>',
        # stiff, non-bouncy contacts: a wall stops the car within a few centimetres
        f'  <default><geom solref="{_f(2 * cfg.sim_dt)} 1" solimp="0.99 0.999 0.001"/></default>',
        '  <worldbody>',
        '    <geom name="ground" type="plane" size="0 0 1" material="town" rgba="0.34 0.5 0.24 1"'
        ' contype="0" conaffinity="0"/>',
    ]
    for i in range(MAX_BOXES):
        b = boxes[i]
        r, g, bl = rgb[i]
        lines.append(
            f'    <geom type="box" pos="{_f(b[0])} {_f(b[1])} {_f(b[2])}" size="{_f(b[3])} {_f(b[4])} {_f(b[5])}"'
            f' euler="0 0 {_f(b[6])}" rgba="{_f(r)} {_f(g)} {_f(bl)} 1" material="town" group="0"'
            ' contype="0" conaffinity="0"/>'
        )
    nc = len(town.collision_boxes)
    for j in range(MAX_COLLIDERS):
        b = coll[j]
        lines.append(
            f'    <geom type="box" pos="{_f(b[0])} {_f(b[1])} {_f(b[2])}" size="{_f(b[3])} {_f(b[4])} {_f(b[5])}"'
            f' euler="0 0 {_f(b[6])}" rgba="1 0 1 0" group="3"'
            f' contype="0" conaffinity="{1 if j < nc else 0}" condim="1"/>'
        )
    cam_z = cfg.camera_height - CAR_Z
    hx, hy, hz = CAR_HALF
    lines += [
        f'    <body name="car" pos="0 0 {_f(CAR_Z)}">',
        f'      <inertial pos="0 0 0" mass="{_f(CAR_MASS)}" diaginertia="{" ".join(_f(v) for v in _INERTIA)}"/>',
        '      <joint name="car_x" type="slide" axis="1 0 0"/>',
        '      <joint name="car_y" type="slide" axis="0 1 0"/>',
        '      <joint name="car_yaw" type="hinge" axis="0 0 1"/>',
        f'      <geom name="car_geom" type="box" size="{_f(hx)} {_f(hy)} {_f(hz)}" rgba="0.8 0.1 0.1 1"'
        ' material="town" group="1" contype="0" conaffinity="0" mass="0"/>',
        f'      <geom name="car_collider" type="capsule" fromto="{_f(-(hx - CAR_RADIUS))} 0 0 {_f(hx - CAR_RADIUS)} 0 0"'
        f' size="{_f(CAR_RADIUS)}" rgba="0.8 0.1 0.1 0" group="1" contype="1" conaffinity="0" condim="1"'
        ' mass="0"/>',
        f'      <camera name="ego" pos="{_f(CAMERA_FORWARD)} 0 {_f(cam_z)}" xyaxes="0 -1 0 0 0 1"'
        f' fovy="{_f(cfg.fov_deg)}"/>',
        '    </body>',
        '  </worldbody>',
        '  <actuator>',
        f'    <velocity name="act_vx" joint="car_x" kv="{_f(KV_LINEAR)}"/>',
        f'    <velocity name="act_vy" joint="car_y" kv="{_f(KV_LINEAR)}"/>',
        f'    <velocity name="act_wz" joint="car_yaw" kv="{_f(KV_YAW)}"/>',
        '  </actuator>',
        '</mujoco>',
    ]
    return "\n".join(lines) + "\n"


def build_model(town: _towns.Town, cfg: EnvConfig | None = None):
    """The compiled `mujoco.MjModel` of `town` (ngeom == MAX_GEOMS for every town)."""
    import mujoco

    model = mujoco.MjModel.from_xml_string(build_mjcf(town, cfg))
    assert model.ngeom == MAX_GEOMS, (model.ngeom, MAX_GEOMS)
    return model


def car_pose_from_qpos(qpos):
    """(x, y, yaw) of the car from qpos (..., 3) (numpy or jax arrays)."""
    return qpos[..., 0], qpos[..., 1], qpos[..., 2]


def qpos_for_pose(x, y, yaw):
    """qpos (..., 3) that puts the car at (x, y) with heading yaw (numpy or jax inputs)."""
    try:
        import jax.numpy as jnp

        if any(isinstance(v, jnp.ndarray) and not isinstance(v, np.ndarray) for v in (x, y, yaw)):
            return jnp.stack(jnp.broadcast_arrays(x, y, yaw), -1).astype(jnp.float32)
    except ImportError:  # pragma: no cover
        pass
    return np.stack(np.broadcast_arrays(np.asarray(x, np.float64), y, yaw), -1)


def camera_pose(x, y, yaw, cfg: EnvConfig | None = None):
    """World position (3,) and yaw of camera "ego" for the car pose (x, y, yaw) (jax-traceable)."""
    import jax.numpy as jnp

    cfg = cfg or EnvConfig()
    x, y, yaw = jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32), jnp.asarray(yaw, jnp.float32)
    pos = jnp.stack([x + CAMERA_FORWARD * jnp.cos(yaw), y + CAMERA_FORWARD * jnp.sin(yaw),
                     jnp.full_like(x, cfg.camera_height)], -1)
    return pos, yaw
