"""PID waypoint tracker for a kinematic unicycle car (pure functions, NamedTuple state).

Conventions
-----------
* Frames: the controller works in the **world frame**. `pose = [x, y, yaw]` (metres, radians,
  yaw counter-clockwise from +x), `waypoints (W, 2)` world-frame metres. A policy emits waypoints in
  the robot frame of the pose at the *start* of the policy call; convert them once per call with
  `robot_to_world(pose_at_call_start, waypoints)` (the env does this) and keep the world-frame
  targets fixed for the whole call, so the car tracks what the policy saw.
* Command: world-frame `[vx, vy, wz]` (m/s, m/s, rad/s) for the velocity actuators, from a
  unicycle: commanded forward speed `v` along the current heading -> `(v cos yaw, v sin yaw)`.
* `speed` is the measured forward speed (m/s, signed, along the heading).

Algorithm (one call per simulation step)
----------------------------------------
1. Target selection: the target index advances past every waypoint that is within
   `reach_radius` or already behind the car (its projection on the next segment is passed).
   It never goes back and stops at the last waypoint.
2. Steering: heading error `e` to the target waypoint, PID on `e` -> yaw rate, clipped to
   `+-max_yaw_rate`. The derivative is skipped on the step where the target changes (no kick).
3. Throttle: target speed = cruise speed, reduced in sharp turns (`cos(e)` factor and a
   lateral-acceleration limit `v |wz| <= max_lat_accel`) and before the last waypoint (braking
   distance `v^2 / (2 max_decel)` to it, so the car stops *at* it and never drives past the last
   commanded point). Speed error -> acceleration (PI), clipped to `[-max_decel, max_accel]`,
   integrated into the commanded speed, clipped to `[0, max_speed]` and to
   `speed + windup_margin` (a car held by a wall does not wind its command up).
4. Arrival: within `stop_radius` of the last waypoint (or past it) the car is commanded to stop
   and to hold its heading (`arrived` latches until `begin_call`).

Hyper-parameters live in `PIDParams` (a NamedTuple of floats, a pytree, so it can be traced or
vmapped); the dynamic memory in `PIDState`. `begin_call` resets the per-call part of the state
(target index, heading PID memory) and keeps the commanded speed, so speed is continuous
across replans.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class PIDParams(NamedTuple):
    cruise_speed: float = 5.0  # m/s
    max_speed: float = 8.0  # m/s, hard limit of the commanded speed
    max_yaw_rate: float = 1.2  # rad/s
    max_accel: float = 3.0  # m/s^2
    max_decel: float = 6.0  # m/s^2 (braking)
    max_lat_accel: float = 4.0  # m/s^2, v * |wz| limit -> slow down in sharp turns
    kp_yaw: float = 2.5  # 1/s
    ki_yaw: float = 0.0
    kd_yaw: float = 0.05
    kp_speed: float = 2.0  # 1/s
    ki_speed: float = 0.0
    reach_radius: float = 1.5  # m, a waypoint this close counts as reached
    stop_radius: float = 0.3  # m, arrival at the last waypoint
    windup_margin: float = 1.0  # m/s, command at most this much above the measured speed
    min_turn_factor: float = 0.2  # cruise speed fraction kept at 90+ degrees heading error
    integral_limit: float = 2.0


class PIDState(NamedTuple):
    target: jax.Array  # int32 (), index of the current target waypoint
    v_cmd: jax.Array  # float32 (), last commanded forward speed
    yaw_int: jax.Array  # float32 (), integral of the heading error
    yaw_err: jax.Array  # float32 (), previous heading error
    speed_int: jax.Array  # float32 (), integral of the speed error
    arrived: jax.Array  # bool (), stopped at the last waypoint


def params_from_config(cfg, **overrides) -> PIDParams:
    """PIDParams from an `EnvConfig` (cruise/max speed, yaw rate, accelerations if present)."""
    kw = dict(cruise_speed=float(cfg.cruise_speed), max_speed=float(cfg.max_speed),
              max_yaw_rate=float(cfg.max_yaw_rate))
    for name in ("max_accel", "max_decel", "reach_radius"):
        if hasattr(cfg, name):
            kw[name] = float(getattr(cfg, name))
    kw.update(overrides)
    p = PIDParams(**kw)
    validate_params(p)
    return p


def validate_params(p: PIDParams) -> None:
    for name in ("cruise_speed", "max_speed", "max_yaw_rate", "max_accel", "max_decel",
                 "max_lat_accel", "reach_radius", "stop_radius"):
        v = float(getattr(p, name))
        if not v > 0:
            raise ValueError(f"PIDParams.{name} must be > 0, got {v!r}")
    if float(p.cruise_speed) > float(p.max_speed):
        raise ValueError(f"PIDParams.cruise_speed={p.cruise_speed} exceeds max_speed={p.max_speed}")
    if float(p.stop_radius) > float(p.reach_radius):
        raise ValueError("PIDParams.stop_radius must be <= reach_radius")


def init_pid_state(v_cmd: float | jax.Array = 0.0) -> PIDState:
    f = jnp.float32
    return PIDState(target=jnp.zeros((), jnp.int32), v_cmd=jnp.asarray(v_cmd, f),
                    yaw_int=jnp.zeros((), f), yaw_err=jnp.zeros((), f),
                    speed_int=jnp.zeros((), f), arrived=jnp.zeros((), bool))


def begin_call(state: PIDState) -> PIDState:
    """Reset the per-call memory (new waypoints) and keep the commanded speed."""
    return init_pid_state(state.v_cmd)._replace(speed_int=state.speed_int)


def wrap_angle(a: jax.Array) -> jax.Array:
    """Angle to [-pi, pi)."""
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def robot_to_world(pose: jax.Array, points: jax.Array) -> jax.Array:
    """Robot-frame points (..., 2) [forward, left] at `pose` [x, y, yaw] -> world frame (..., 2)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x = pose[0] + c * points[..., 0] - s * points[..., 1]
    y = pose[1] + s * points[..., 0] + c * points[..., 1]
    return jnp.stack([x, y], -1)


def world_to_robot(pose: jax.Array, points: jax.Array) -> jax.Array:
    """Inverse of `robot_to_world`."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    dx = points[..., 0] - pose[0]
    dy = points[..., 1] - pose[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def _select_target(p: PIDParams, start: jax.Array, xy: jax.Array, wps: jax.Array) -> jax.Array:
    """First index >= start whose waypoint is neither within reach_radius nor already passed."""
    w = wps.shape[0]
    idx = jnp.arange(w)
    dist = jnp.linalg.norm(wps - xy, axis=-1)
    # "passed": the car is beyond waypoint j along the direction of segment j -> j+1
    nxt = jnp.concatenate([wps[1:], wps[-1:]], 0)
    seg = nxt - wps
    passed = (jnp.sum((xy - wps) * seg, -1) > 0) & (jnp.sum(seg * seg, -1) > 1e-12)
    reached = (dist < p.reach_radius) | passed
    pending = (idx >= start) & ~reached
    first = jnp.argmax(pending)  # 0 if none pending -> handled below
    return jnp.where(jnp.any(pending), first, w - 1).astype(jnp.int32)


def pid_control(params: PIDParams, state: PIDState, pose: jax.Array, speed: jax.Array,
                waypoints: jax.Array, dt: float | jax.Array) -> tuple[jax.Array, PIDState]:
    """One control step. Returns (world-frame command [vx, vy, wz], new state).

    `waypoints (W, 2)` are world-frame (see module docstring); `dt` the simulation step (s).
    """
    p = params
    f32 = jnp.float32
    pose = jnp.asarray(pose, f32)
    speed = jnp.asarray(speed, f32)
    wps = jnp.asarray(waypoints, f32)
    if wps.ndim != 2 or wps.shape[-1] != 2:
        raise ValueError(f"pid_control: waypoints must be (W, 2), got {wps.shape}")
    if pose.shape != (3,):
        raise ValueError(f"pid_control: pose must be (3,) [x, y, yaw], got {pose.shape}")
    w = wps.shape[0]
    xy, yaw = pose[:2], pose[2]

    target = _select_target(p, state.target, xy, wps)
    tgt = wps[target]
    to_tgt = tgt - xy
    d_tgt = jnp.linalg.norm(to_tgt)
    # distance still to drive: to the target, then along the remaining segments
    seg_len = jnp.linalg.norm(wps[1:] - wps[:-1], axis=-1) if w > 1 else jnp.zeros((0,), f32)
    rest = jnp.sum(jnp.where(jnp.arange(w - 1) >= target, seg_len, 0.0))
    remaining = d_tgt + rest

    last = target == w - 1
    last_passed = last & (jnp.dot(xy - tgt, tgt - wps[max(w - 2, 0)]) > 0) & (w > 1)
    arrived = state.arrived | (last & (d_tgt < p.stop_radius)) | last_passed

    # steering
    bearing = jnp.arctan2(to_tgt[1], to_tgt[0])
    err = wrap_angle(bearing - yaw)
    err = jnp.where(arrived, 0.0, err)
    same_target = target == state.target
    d_err = jnp.where(same_target, wrap_angle(err - state.yaw_err) / dt, 0.0)
    yaw_int = jnp.clip(state.yaw_int + err * dt, -p.integral_limit, p.integral_limit)
    wz = p.kp_yaw * err + p.ki_yaw * yaw_int + p.kd_yaw * d_err
    wz = jnp.clip(wz, -p.max_yaw_rate, p.max_yaw_rate)
    wz = jnp.where(arrived, 0.0, wz)

    # target speed: cruise, slowed in sharp turns and before the last waypoint
    turn = jnp.clip(jnp.cos(err), p.min_turn_factor, 1.0)
    v_t = p.cruise_speed * turn
    v_t = jnp.minimum(v_t, p.max_lat_accel / jnp.maximum(jnp.abs(wz), 1e-3))
    brake_d = jnp.maximum(remaining - p.stop_radius, 0.0)
    v_t = jnp.minimum(v_t, jnp.sqrt(2.0 * p.max_decel * brake_d))
    v_t = jnp.where(arrived, 0.0, jnp.minimum(v_t, p.max_speed))

    # throttle: PI on the speed error -> acceleration -> commanded speed
    e_v = v_t - speed
    speed_int = jnp.clip(state.speed_int + e_v * dt, -p.integral_limit, p.integral_limit)
    acc = jnp.clip(p.kp_speed * e_v + p.ki_speed * speed_int, -p.max_decel, p.max_accel)
    v_cmd = state.v_cmd + acc * dt
    v_cmd = jnp.minimum(v_cmd, jnp.maximum(speed, 0.0) + p.windup_margin)
    v_cmd = jnp.clip(v_cmd, 0.0, p.max_speed)
    # the brake must be able to reach zero at the waypoint even if the actuator lags
    v_cmd = jnp.minimum(v_cmd, jnp.maximum(v_t, state.v_cmd - p.max_decel * dt))

    cmd = jnp.stack([v_cmd * jnp.cos(yaw), v_cmd * jnp.sin(yaw), wz]).astype(f32)
    new = PIDState(target=target, v_cmd=v_cmd.astype(f32), yaw_int=yaw_int.astype(f32),
                   yaw_err=err.astype(f32), speed_int=speed_int.astype(f32), arrived=arrived)
    return cmd, new


def hermite_targets(waypoints: jax.Array, n_exec: int, points_per_segment: int) -> jax.Array:
    """Dense targets along a C1 curve through the executed waypoints (robot frame in and out).

    A cubic Hermite spline from the car (the origin) through `waypoints[:n_exec]`, with
    Catmull-Rom tangents: central differences of the whole plan at the waypoints, one-sided at
    its ends (at the car, the chord to the first waypoint): `points_per_segment` points per
    segment, the segment's end included, `(n_exec * points_per_segment, 2)`. Tracked by
    `pid_control`, the car follows the curve the plan samples instead of heading straight at a
    waypoint 5 m away and cutting the turn by the chord's sagitta (0.4-0.9 m at the towns' 4-8 m
    junction radii); with the shipped policy, whose left turns run wide, that cut is what keeps
    the car off the outer curb (docs/results.md, "Left turns run wide").
    """
    wps = jnp.asarray(waypoints, jnp.float32)
    if wps.ndim != 2 or wps.shape[-1] != 2:
        raise ValueError(f"hermite_targets: waypoints must be (H, 2), got {wps.shape}")
    h = wps.shape[0]
    if not 1 <= n_exec <= h:
        raise ValueError(f"hermite_targets: n_exec={n_exec} must be in [1, {h}]")
    if points_per_segment < 1:
        raise ValueError(f"hermite_targets: points_per_segment={points_per_segment} must be >= 1")
    pts = jnp.concatenate([jnp.zeros((1, 2), jnp.float32), wps], 0)  # (H + 1, 2), the car first
    first = pts[1] - pts[0]  # the car is the first point: a Catmull-Rom end tangent along the chord
    inner = 0.5 * (pts[2:] - pts[:-2])
    last = pts[-1:] - pts[-2:-1]
    tangents = jnp.concatenate([first[None], inner, last], 0)  # (H + 1, 2)
    u = jnp.arange(1, points_per_segment + 1, dtype=jnp.float32) / points_per_segment
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    p0, p1 = pts[:n_exec], pts[1:n_exec + 1]
    m0, m1 = tangents[:n_exec], tangents[1:n_exec + 1]
    curve = (h00[None, :, None] * p0[:, None] + h10[None, :, None] * m0[:, None]
             + h01[None, :, None] * p1[:, None] + h11[None, :, None] * m1[:, None])
    return curve.reshape(n_exec * points_per_segment, 2)


def tracked_targets(waypoints, n_exec: int, tracking: str = "waypoints", points_per_segment: int = 5):
    """The robot-frame targets the PID follows for one plan (`EnvConfig.tracking`): its first
    `n_exec` waypoints, or, for "spline", `hermite_targets` through them."""
    if tracking == "spline":
        return hermite_targets(waypoints, n_exec, points_per_segment)
    return waypoints[:n_exec]


def unicycle_step(pose: jax.Array, cmd: jax.Array, dt: float | jax.Array) -> jax.Array:
    """Ideal kinematics of a world-frame command (for tests and the expert's previews)."""
    return pose + dt * cmd
