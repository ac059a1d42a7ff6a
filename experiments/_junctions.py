"""Junction-approach states of the towns and which exit a world point took (pure numpy).

An approach state is a car on a lane's centre line, heading along it, some metres before the
lane's end node, where that node offers at least two exits other than the U-turn back. It
carries the three previous context poses (one policy call apart, oldest first) and, for each
exit, the lanes of that exit road and a unit direction from the node into it. `classify_exit`
maps a world point (a plan's end point, the car's later position) to one exit or -1.

Run `python experiments/_junctions.py` for a self-check: counts per town and asserts.
"""

from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vanderer_jax.env import towns  # noqa: E402

CALL_SPACING_M = 4.5  # the car drives ~3.75-5 m per policy call
EXIT_PROBE_M = 15.0  # exit direction: node -> the point this far into the exit lane
CONTEXT_POSES = 3


@dataclass(frozen=True)
class ApproachState:
    town: str
    lane: int  # approach lane id
    node: int  # the junction the lane ends at
    from_node: int  # where the approach lane comes from (the U-turn's destination)
    dist: float  # metres from the car to the node along the lane (+ the lane-end gap)
    pose: np.ndarray  # (3,) [x, y, yaw] world
    context: np.ndarray  # (3, 3) the previous poses, oldest first (CALL_SPACING_M apart)
    node_xy: np.ndarray  # (2,)
    node_radius: float
    exit_nodes: tuple  # (E,) the node each exit road leads to
    exit_lanes: tuple  # (E,) tuples of lane ids leaving `node` towards exit_nodes[e]
    exit_dirs: np.ndarray  # (E, 2) unit directions node -> EXIT_PROBE_M into the exit
    back_dir: np.ndarray  # (2,) unit direction node -> EXIT_PROBE_M back along the approach lane
    meta: dict = field(default_factory=dict)

    @property
    def poses(self) -> np.ndarray:
        """(4, 3): the 3 context poses and the current one, oldest first."""
        return np.concatenate([self.context, self.pose[None]], 0).astype(np.float32)


def _pose_at(pl: np.ndarray, s: float) -> np.ndarray:
    p, t = towns._point_at(pl, s)
    return np.array([p[0], p[1], math.atan2(t[1], t[0])], np.float32)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return (v / max(np.linalg.norm(v), 1e-9)).astype(np.float32)


def exit_roads(town: towns.Town, lane: int):
    """(exit_nodes, exit_lanes, exit_dirs, back_dir) of the junction that `lane` ends at."""
    a, b = (int(v) for v in town.lane_edge[lane])
    node = town.nodes[b].astype(np.float64)
    exit_nodes = tuple(c for c in town.successors(b) if c != a)
    exit_lanes, dirs = [], []
    for c in exit_nodes:
        ids = tuple(town.lanes_between(b, c))
        exit_lanes.append(ids)
        # all lanes of one road: their probes' mean (multi-lane roads are one exit)
        probes = [towns._point_at(town.lane_polylines[i],
                                  min(EXIT_PROBE_M, towns._polyline_length(town.lane_polylines[i])))[0]
                  for i in ids]
        dirs.append(_unit(np.mean(probes, 0) - node))
    pl = town.lane_polylines[lane]
    length = towns._polyline_length(pl)
    back = towns._point_at(pl, max(length - EXIT_PROBE_M, 0.0))[0]
    return exit_nodes, tuple(exit_lanes), np.asarray(dirs, np.float32).reshape(-1, 2), _unit(back - node)


def qualifying_lanes(town: towns.Town, min_exits: int = 2) -> list[int]:
    """Lanes whose end node has >= `min_exits` exits other than the U-turn, long enough to
    hold the context poses behind a car at the lane's end."""
    out = []
    for i, (a, b) in enumerate(town.lane_edge):
        if len([c for c in town.successors(int(b)) if c != a]) < min_exits:
            continue
        if towns._polyline_length(town.lane_polylines[i]) < CONTEXT_POSES * CALL_SPACING_M + 4.0:
            continue
        out.append(i)
    return out


def make_state(town: towns.Town, lane: int, dist: float | None = None,
               before_lane_end: float | None = None, meta: dict | None = None) -> ApproachState:
    """The approach state on `lane` at `dist` metres before its end node, or (if
    `before_lane_end` is given) that many metres before the lane's end.

    The distance to the node counts the lane-end gap as the node's radius (lanes stop
    node_radius before the node), so arclength-to-lane-end = dist - node_radius. The car is
    kept >= 1 m before the lane's end and its oldest context pose >= 0 m after the lane's start
    (the state's `dist` is the one actually used)."""
    a, b = (int(v) for v in town.lane_edge[lane])
    pl = town.lane_polylines[lane]
    length = towns._polyline_length(pl)
    r = float(town.node_radius[b])
    to_end = before_lane_end if before_lane_end is not None else dist - r
    s = float(np.clip(length - to_end, CONTEXT_POSES * CALL_SPACING_M, length - 1.0))
    pose = _pose_at(pl, s)
    ctx = np.stack([_pose_at(pl, s - k * CALL_SPACING_M) for k in range(CONTEXT_POSES, 0, -1)])
    exit_nodes, exit_lanes, exit_dirs, back_dir = exit_roads(town, lane)
    return ApproachState(
        town=town.name, lane=int(lane), node=b, from_node=a, dist=float(length - s + r),
        pose=pose, context=ctx.astype(np.float32), node_xy=town.nodes[b].astype(np.float32),
        node_radius=r, exit_nodes=exit_nodes, exit_lanes=exit_lanes, exit_dirs=exit_dirs,
        back_dir=back_dir, meta=dict(meta or {}))


def approach_states(town_name: str, n_per_town: int, seed: int, dist=(15.0, 30.0),
                    before_lane_end: float | None = None) -> list[ApproachState]:
    """`n_per_town` deterministic approach states of `town_name`.

    The qualifying lanes are shuffled with (seed, town) and taken in turn, so states cover
    every qualifying lane before any lane repeats; each state's distance to the node is drawn
    uniformly from `dist` (or fixed at `before_lane_end` metres before the lane's end)."""
    town = towns.get_town(town_name)
    lanes = qualifying_lanes(town)
    if not lanes:
        return []
    rng = np.random.default_rng([int(seed), towns.TOWN_NAMES.index(town_name), 4242])
    order = [lanes[i] for i in rng.permutation(len(lanes))]
    out = []
    for k in range(n_per_town):
        lane = order[k % len(order)]
        d = float(rng.uniform(*dist))
        out.append(make_state(town, lane, dist=d, before_lane_end=before_lane_end,
                              meta={"index": k}))
    return out


def study_parser(description: str, states_per_town: int):
    """The arguments every approach-state study takes (--preset, --towns, --states-per-town,
    --seed); the study adds its own."""
    import argparse

    p = argparse.ArgumentParser(description=description)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--towns", default="town01,town02,town03,town04,town05")
    p.add_argument("--states-per-town", type=int, default=states_per_town)
    p.add_argument("--seed", type=int, default=0)
    return p


def approach_study(towns_arg: str, preset: str, states_per_town: int, seed: int):
    """What the approach-state studies share: (town names, the preset, one env over those towns,
    {town: `approach_states`}) from the comma-separated `towns_arg`."""
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env

    town_names = [t for t in towns_arg.split(",") if t]
    base = get_preset(preset)
    env = make_env(tuple(town_names), base.env)
    return town_names, base, env, {t: approach_states(t, states_per_town, seed) for t in town_names}


def classify_exit(state: ApproachState, world_xy, min_radius: float | None = None) -> int:
    """Which exit of `state`'s junction the world point (2,) lies in, or -1.

    The rule: a point nearer to the node than `min_radius` (default: the node's radius, where
    lanes stop) is still in the junction: -1. Otherwise the direction node -> point is compared
    by cosine with every exit direction and with the direction back along the approach lane;
    the best exit wins, and a point best aligned with the way back (behind the junction, or a
    U-turn) is -1."""
    p = np.asarray(world_xy, np.float64).reshape(2)
    v = p - state.node_xy
    r = state.node_radius if min_radius is None else min_radius
    n = float(np.linalg.norm(v))
    if n < r or len(state.exit_dirs) == 0:
        return -1
    cos = state.exit_dirs @ (v / n)
    if float(state.back_dir @ (v / n)) >= float(cos.max()):
        return -1
    return int(np.argmax(cos))


def classify_exits(state: ApproachState, world_xy) -> np.ndarray:
    """`classify_exit` of each of (N, 2) points: (N,) int."""
    return np.array([classify_exit(state, p) for p in np.asarray(world_xy).reshape(-1, 2)], np.int64)


def robot_to_world(pose, pts) -> np.ndarray:
    """Robot-frame points (..., 2) [forward, left] at pose [x, y, yaw] -> world (..., 2);
    numpy twin of `vanderer_jax.env.controller.robot_to_world`."""
    pts = np.asarray(pts, np.float64)
    c, s = math.cos(float(pose[2])), math.sin(float(pose[2]))
    x = pose[0] + c * pts[..., 0] - s * pts[..., 1]
    y = pose[1] + s * pts[..., 0] + c * pts[..., 1]
    return np.stack([x, y], -1)


def exit_lane_poses(state: ApproachState, exit_index: int, n: int = 8, spacing: float = 5.0,
                    start: float = 0.0) -> np.ndarray:
    """(n, 3) poses along exit `exit_index`'s (rightmost) lane from the junction outward,
    every `spacing` metres from arclength `start`, heading along the lane (clamped to the lane)."""
    town = towns.get_town(state.town)
    lane = state.exit_lanes[exit_index][-1]
    pl = town.lane_polylines[lane]
    length = towns._polyline_length(pl)
    return np.stack([_pose_at(pl, min(start + k * spacing, length - 0.5)) for k in range(n)])


def write_results(stem: str, payload: dict, text: str) -> None:
    """`<stem>.json` (payload) and `<stem>.md` (text), and the text on stdout."""
    import json

    os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
    with open(stem + ".json", "w") as f:
        json.dump(payload, f, indent=1)
    with open(stem + ".md", "w") as f:
        f.write(text)
    print(text)
    print(f"wrote {stem}.json and {stem}.md")


def _self_check() -> None:
    total = 0
    for name in towns.TOWN_NAMES:
        town = towns.get_town(name)
        lanes = qualifying_lanes(town)
        states = approach_states(name, 12, seed=0)
        n_exits = [len(s.exit_nodes) for s in states]
        print(f"{name}: {len(town.lane_edge)} lanes, {len(lanes)} qualifying approach lanes, "
              f"exits per state {sorted(set(n_exits))}")
        assert len(states) == 12 and len({s.lane for s in states}) == min(12, len(lanes))
        again = approach_states(name, 12, seed=0)
        assert all(np.array_equal(a.pose, b.pose) for a, b in zip(states, again)), "not deterministic"
        for lane in lanes:
            st = make_state(town, lane, dist=20.0)
            assert len(st.exit_nodes) >= 2 and st.from_node not in st.exit_nodes
            # context poses: oldest first, CALL_SPACING_M apart, behind the car
            steps = np.linalg.norm(np.diff(st.poses[:, :2], axis=0), axis=1)
            assert np.all(np.abs(steps - CALL_SPACING_M) < 0.6), steps
            assert classify_exit(st, st.pose[:2]) == -1, "the car before the junction must be -1"
            assert classify_exit(st, st.node_xy) == -1
            for e, ids in enumerate(st.exit_lanes):
                for li in ids:
                    p, _ = towns._point_at(town.lane_polylines[li], 20.0)
                    got = classify_exit(st, p)
                    assert got == e, (name, lane, e, li, got)
                # the exit-lane poses also lie in that exit (past the junction disc)
                assert classify_exit(st, exit_lane_poses(st, e)[-1, :2]) == e
            # robot-frame conversion agrees with a point 10 m straight ahead
            ahead = robot_to_world(st.pose, np.array([10.0, 0.0]))
            assert abs(np.linalg.norm(ahead - st.pose[:2]) - 10.0) < 1e-4
            total += 1
        st = make_state(town, lanes[0], before_lane_end=3.0)
        assert abs(st.dist - (3.0 + st.node_radius)) < 1e-3
    print(f"self-check passed on {total} approach lanes")


if __name__ == "__main__":
    _self_check()
