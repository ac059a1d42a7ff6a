"""PID waypoint tracker on an ideal unicycle: straight lane, 90-degree turn, limits, frames."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.config import EnvConfig
from vanderer_jax.env import controller as C

DT = 0.05


def _drive(params, waypoints, pose0, steps, v0=0.0, lag=0.0):
    """Closed loop on an ideal unicycle; the actuator optionally lags (first order, tau=lag)."""
    wps = jnp.asarray(waypoints, jnp.float32)

    def body(carry, _):
        pose, v, w, st = carry
        cmd, st = C.pid_control(params, st, pose, v, wps, DT)
        v_cmd = jnp.hypot(cmd[0], cmd[1])
        a = 1.0 if lag == 0 else DT / (lag + DT)
        v = v + a * (v_cmd - v)
        w = w + a * (cmd[2] - w)
        pose = pose + DT * jnp.stack([v * jnp.cos(pose[2]), v * jnp.sin(pose[2]), w])
        return (pose, v, w, st), (pose, v, w, cmd, st.v_cmd)

    init = (jnp.asarray(pose0, jnp.float32), jnp.float32(v0), jnp.float32(0.0),
            C.init_pid_state(v0))
    _, out = jax.lax.scan(body, init, None, length=steps)
    return jax.tree.map(np.asarray, out)


def _check_limits(p, v, w, cmd, vcmd):
    speed_cmd = np.hypot(cmd[:, 0], cmd[:, 1])
    assert speed_cmd.max() <= p.max_speed + 1e-5
    assert np.abs(cmd[:, 2]).max() <= p.max_yaw_rate + 1e-5
    acc = np.diff(np.concatenate([[0.0], vcmd])) / DT
    assert acc.max() <= p.max_accel + 1e-3
    assert acc.min() >= -p.max_decel - 1e-3
    assert v.max() <= p.max_speed + 1e-5


@pytest.mark.parametrize("lag", [0.0, 0.1])
def test_straight_lane_reaches_final_waypoint(lag):
    p = C.PIDParams()
    wps = np.stack([np.arange(1, 9) * 5.0, np.zeros(8)], -1)  # 40 m straight ahead
    pose, v, w, cmd, vcmd = _drive(p, wps, [0.0, 0.0, 0.0], 300, lag=lag)
    assert np.linalg.norm(pose[-1, :2] - wps[-1]) < 1.0
    assert abs(pose[-1, 1]) < 1e-4 and abs(v[-1]) < 0.05  # stopped, on the lane
    assert v.max() > 0.9 * p.cruise_speed  # it does cruise
    assert pose[:, 0].max() < wps[-1, 0] + 1.0  # never drives past the last point by > 1 m
    _check_limits(p, v, w, cmd, vcmd)


@pytest.mark.parametrize("lag", [0.0, 0.1])
def test_ninety_degree_turn(lag):
    p = C.PIDParams()
    a = np.stack([np.arange(1, 5) * 5.0, np.zeros(4)], -1)  # to (20, 0)
    b = np.stack([np.full(4, 20.0), np.arange(1, 5) * 5.0], -1)  # then up to (20, 20)
    wps = np.concatenate([a, b])
    pose, v, w, cmd, vcmd = _drive(p, wps, [0.0, 0.0, 0.0], 400, lag=lag)
    assert np.linalg.norm(pose[-1, :2] - wps[-1]) < 1.0
    assert abs(C.wrap_angle(jnp.float32(pose[-1, 2] - np.pi / 2))) < 0.3  # heading up the street
    # the corner is cut by at most a few metres and the car slows for it
    near_corner = np.linalg.norm(pose[:, :2] - np.array([20.0, 0.0]), axis=-1) < 4.0
    assert v[near_corner].min() < 0.8 * p.cruise_speed
    _check_limits(p, v, w, cmd, vcmd)


def test_keeps_cruising_when_far_from_last_waypoint():
    p = C.PIDParams()
    wps = np.array([[5.0, 0.0], [10.0, 0.0]])
    # one policy call (20 steps) from cruise speed: no braking, ~5 m driven
    pose, v, *_ = _drive(p, wps, [0.0, 0.0, 0.0], 20, v0=5.0)
    assert abs(pose[-1, 0] - 5.0) < 0.3
    assert v.min() > 4.9


def test_waypoint_behind_turns_and_slows():
    p = C.PIDParams()
    wps = np.array([[-10.0, 0.0]])
    pose, v, w, cmd, vcmd = _drive(p, wps, [0.0, 0.0, 0.0], 400)
    assert np.linalg.norm(pose[-1, :2] - wps[-1]) < 1.0
    _check_limits(p, v, w, cmd, vcmd)


def test_frames_roundtrip_and_unicycle_command():
    pose = jnp.array([3.0, -2.0, 0.7])
    pts = jnp.array([[1.0, 0.0], [0.0, 2.0], [-3.0, 1.5]])
    w = C.robot_to_world(pose, pts)
    np.testing.assert_allclose(C.world_to_robot(pose, w), pts, atol=1e-6)
    np.testing.assert_allclose(w[0], [3 + np.cos(0.7), -2 + np.sin(0.7)], atol=1e-6)
    # forward: the command is parallel to the heading
    cmd, st = C.pid_control(C.PIDParams(), C.init_pid_state(2.0), pose, jnp.float32(2.0),
                            C.robot_to_world(pose, jnp.array([[20.0, 0.0], [40.0, 0.0]])), DT)
    np.testing.assert_allclose(np.arctan2(cmd[1], cmd[0]), 0.7, atol=1e-5)
    assert abs(float(cmd[2])) < 1e-4


def test_begin_call_keeps_speed_and_params_from_config():
    st = C.init_pid_state(4.0)._replace(target=jnp.int32(3), arrived=jnp.bool_(True))
    st2 = C.begin_call(st)
    assert int(st2.target) == 0 and not bool(st2.arrived) and float(st2.v_cmd) == 4.0
    p = C.params_from_config(EnvConfig(cruise_speed=4.0, max_speed=6.0))
    assert p.cruise_speed == 4.0 and p.max_speed == 6.0
    with pytest.raises(ValueError, match="cruise_speed"):
        C.params_from_config(EnvConfig(cruise_speed=7.0, max_speed=6.0))
    with pytest.raises(ValueError, match="waypoints"):
        C.pid_control(p, st, jnp.zeros(3), 0.0, jnp.zeros((4, 3)), DT)


def test_hermite_targets_follow_the_arc_the_waypoints_sample():
    """Through waypoints 5 m apart on a 6 m-radius arc the spline cuts the arc by at most 0.35 m
    from the car to the first waypoint (the chord: 0.51 m) and 0.1 m after it; its ends are the
    waypoints."""
    R = 6.0
    th = np.arange(1, 9) * 5.0 / R
    wps = np.stack([R * np.sin(th), R * (1 - np.cos(th))], -1).astype(np.float32)
    c = np.asarray(C.hermite_targets(jnp.asarray(wps), 2, 5))
    assert c.shape == (10, 2)
    np.testing.assert_allclose(c[[4, 9]], wps[:2], atol=1e-5)
    off = np.hypot(c[:, 0], c[:, 1] - R) - R
    assert np.abs(off[:5]).max() < 0.35 and np.abs(off[5:]).max() < 0.1
    mid_chord = wps[0] / 2
    assert R - np.hypot(mid_chord[0], mid_chord[1] - R) > 0.5
    # on a straight lane the targets are the segment's points
    straight = np.stack([np.arange(1, 9) * 5.0, np.zeros(8)], -1).astype(np.float32)
    np.testing.assert_allclose(C.hermite_targets(jnp.asarray(straight), 2, 5)[:, 0], np.arange(1, 11), atol=1e-5)
    with pytest.raises(ValueError, match="n_exec"):
        C.hermite_targets(jnp.asarray(wps), 9, 5)
    with pytest.raises(ValueError):
        EnvConfig(tracking="bezier")


def test_reach_radius_from_config_cuts_the_corner_further_inside():
    """`EnvConfig.reach_radius` reaches the PID; a larger one moves on to the next waypoint
    earlier, so the car passes a 90-degree corner further inside (from the corner point, into
    x < 20, y > 0); one below the stop radius is refused."""
    a = np.stack([np.arange(1, 5) * 5.0, np.zeros(4)], -1)
    b = np.stack([np.full(4, 20.0), np.arange(1, 5) * 5.0], -1)
    wps = np.concatenate([a, b])
    gaps = {}
    for r in (1.5, 4.0):
        p = C.params_from_config(EnvConfig(reach_radius=r))
        assert p.reach_radius == r
        pose, *_ = _drive(p, wps, [0.0, 0.0, 0.0], 400)
        d = pose[:, :2] - np.array([20.0, 0.0])
        i = np.argmin(np.linalg.norm(d, axis=-1))
        assert d[i, 0] < 0 and d[i, 1] > 0  # the closest pass is on the inner side
        gaps[r] = np.linalg.norm(d[i])
    assert gaps[4.0] > gaps[1.5] + 0.5
    with pytest.raises(ValueError, match="stop_radius"):
        C.params_from_config(EnvConfig(reach_radius=0.2))
