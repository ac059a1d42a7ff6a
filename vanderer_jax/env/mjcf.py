"""MJCF for a town: a ground plane, the town's static boxes (padded to one count) and the car.

Geom ids are the same in every town (one jit compile serves all of them):

- ``GROUND_GEOM = 0``: the ground plane z = 0 (infinite, no collisions);
- ``BOX_GEOM_OFFSET + i`` for i < ``MAX_BOXES``: static box i of ``town.boxes``; slots beyond the
  town's own boxes hold dummy boxes 100 m under the ground that collide with nothing;
- ``CAR_GEOM = MAX_GEOMS - 1``: the car's box.

The car is a body "car" at height ``CAR_Z`` whose frame is never rotated; joints, in this order:
slide "car_x" (world x), slide "car_y" (world y), hinge "car_yaw" (about z), so ``qpos = [x, y,
yaw]`` is the car's pose in the world. Three velocity actuators "act_vx", "act_vy", "act_wz" take
WORLD-frame velocities (m/s, m/s) and the yaw rate (rad/s) as controls (each step removes 80 %
of the velocity error; integrator Euler, see `_TRACK`). Gravity is off and z is
fixed (a planar car). Static collidable boxes have contype=0 conaffinity=1, the car contype=1
conaffinity=0, so only car-world pairs are ever tested. Camera "ego" rides on the car
``CAMERA_FORWARD`` m ahead of its centre at ``cfg.camera_height`` above the ground, looking along
the car's heading (+x at yaw), fovy = ``cfg.fov_deg``.
"""

from __future__ import annotations

import numpy as np

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import towns as _towns

MAX_BOXES = _towns.MAX_TOWN_BOXES  # static box slots in every model
GROUND_GEOM = 0
BOX_GEOM_OFFSET = 1
MAX_GEOMS = MAX_BOXES + 2  # ground + boxes + car: model.ngeom of every town
CAR_GEOM = MAX_GEOMS - 1

CAR_HALF = (2.1, 0.9, 0.75)  # 4.2 x 1.8 x 1.5 m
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
_IZZ = CAR_MASS * ((2 * CAR_HALF[0]) ** 2 + (2 * CAR_HALF[1]) ** 2) / 12.0
KV_YAW = _TRACK * _IZZ / TIMESTEP


def _f(x: float) -> str:
    return f"{float(x):.6g}"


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


def build_mjcf(town: _towns.Town, cfg: EnvConfig | None = None) -> str:
    """The MJCF (XML string) of `town` with the car; see the module docstring for the layout."""
    if not isinstance(town, _towns.Town):
        raise ValueError(f"build_mjcf expects a towns.Town, got {type(town).__name__}")
    cfg = cfg or EnvConfig()
    boxes, rgb, _, collidable, _ = padded_boxes(town)
    lines = [
        f'<mujoco model="vanderer_{town.name}">',
        '  <compiler angle="radian" autolimits="true"/>',
        f'  <option timestep="{_f(cfg.sim_dt)}" integrator="Euler" gravity="0 0 0"/>',
        '  <size memory="8M"/>',
        '  <custom><numeric name="max_geom_pairs" data="4"/></custom>',
        '  <asset><material name="town" rgba="1 1 1 1"/></asset>',
        # stiff, non-bouncy contacts: a wall stops the car within a few centimetres
        f'  <default><geom solref="{_f(2 * cfg.sim_dt)} 1" solimp="0.99 0.999 0.001"/></default>',
        '  <worldbody>',
        '    <geom name="ground" type="plane" size="0 0 1" material="town" rgba="0.34 0.5 0.24 1"'
        ' contype="0" conaffinity="0"/>',
    ]
    for i in range(MAX_BOXES):
        b = boxes[i]
        con = 1 if collidable[i] else 0
        r, g, bl = rgb[i]
        lines.append(
            f'    <geom type="box" pos="{_f(b[0])} {_f(b[1])} {_f(b[2])}" size="{_f(b[3])} {_f(b[4])} {_f(b[5])}"'
            f' euler="0 0 {_f(b[6])}" rgba="{_f(r)} {_f(g)} {_f(bl)} 1" material="town"'
            f' contype="0" conaffinity="{con}" condim="1"/>'
        )
    cam_z = cfg.camera_height - CAR_Z
    hx, hy, hz = CAR_HALF
    lines += [
        f'    <body name="car" pos="0 0 {_f(CAR_Z)}">',
        '      <joint name="car_x" type="slide" axis="1 0 0"/>',
        '      <joint name="car_y" type="slide" axis="0 1 0"/>',
        '      <joint name="car_yaw" type="hinge" axis="0 0 1"/>',
        f'      <geom name="car_geom" type="box" size="{_f(hx)} {_f(hy)} {_f(hz)}" mass="{_f(CAR_MASS)}"'
        ' rgba="0.8 0.1 0.1 1" material="town" contype="1" conaffinity="0" condim="1"/>',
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
