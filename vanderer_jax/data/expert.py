"""The expert driver: CARLA `BasicAgent`'s analogue, batched over many cars, in JAX.

Host side (numpy, once per batch of drives): for each car, from its reset pose, chain random
routes on the town's road graph (each to a random goal 60-300 m of route away, Dijkstra with no
U-turns, `planner.py`) into one long lane-centre polyline (`towns.route_polyline`), resampled every
`resolution` metres and padded to a common length -> `Routes` (B, L, 2).

Device side (ONE jitted `lax.scan` over policy calls, the env step vmapped over cars): at every
call each car projects itself onto its route (search in a forward window from its progress
index, so progress never goes back), takes the next H route points ahead of the projection spaced
by the waypoint spacing, converts them to its robot frame and hands them to the env's `step`,
whose PID controller tracks them for `substeps` simulation steps. Recorded at every call, *before*
the step: the RGB frame, the pose and whether the drive is still good ("alive"). A drive dies at
its first collision, when it strays `max_deviation` m from its route, stalls, or runs out of
route; `cut_drives` then keeps each car's good prefix minus `cut_before` calls (so no kept
trajectory heads into the collision). The same code runs on CPU or GPU.

Env protocol (brax `Env`): `reset(rng) -> State`, `step(state, waypoints (H, 2) robot frame) ->
State`, `state.obs["rgb"] (S, S, 3) uint8`, `state.info["pose"] (3,)`, `state.info["in_collision"]`.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax.data import planner


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    horizon: int = 8  # H waypoints handed to the env per call
    waypoint_spacing: float = 5.0  # metres between them (PolicyConfig.waypoint_spacing)
    resolution: float = 0.5  # metres between route points (spacing must be a multiple)
    min_route: float = 60.0  # route length range to a random goal (BasicAgent's threshold)
    max_route: float = 300.0
    search_window: int = 64  # route points searched ahead of the progress index per call
    max_deviation: float = 3.0  # metres from the route: beyond it the drive dies
    min_move: float = 0.2  # metres per call after the first calls: below it the car stalls
    warmup_calls: int = 3  # calls in which stalling is allowed (start from rest)
    cut_before: int = 3  # calls dropped before a drive's first bad call
    min_drive: int = 12  # shortest kept drive (context 4 + horizon 8)
    route_margin: float = 1.3  # route length = margin x calls x max expected distance per call
    # Noise injection (DART, Laskey et al. 2017): the followed route is shifted sideways by a
    # smooth random offset (an Ornstein-Uhlenbeck process in arc length, std `lateral_noise_m`,
    # correlation length `lateral_noise_length_m`, clipped to +-`lateral_noise_max_m`), so the
    # data holds off-centre states and the drives back towards the centre from them. The labels
    # are the car's future poses, so they show the return. 0 = the clean lane-centre expert.
    lateral_noise_m: float = 0.0
    lateral_noise_length_m: float = 30.0
    lateral_noise_max_m: float = 0.6
    # > 0: the offset fades to 0 over this many metres before every road-graph node's disc (its
    # radius + 2 m) and stays 0 inside it, so the drives cross junctions and corners on the lane
    # centre. Inside a junction no lane centre applies, so `data.recovery` cannot relabel those
    # windows: with the noise there, their labels are the noisy arcs themselves, and a policy
    # trained on them plans turns up to `lateral_noise_max_m` closer to the corner curbs.
    # 0 = noise everywhere.
    lateral_noise_fade_m: float = 0.0
    # The junction arcs' shape (`towns.route_polyline`'s `arc_tangent_scale`). 0.9 (the shipped
    # weights' data) leaves a median 0.36 m between the car and the corner curb in a right turn
    # and 0.56 m in a left one, against 0.83 m on a straight; 1.5 leaves 0.82 m / 0.72 m
    # (experiments/turn_clearance.py) and keeps every way through every junction clear.
    arc_tangent_scale: float = 0.9  # towns.ARC_TANGENT_SCALE (env.towns is imported lazily here)
    # Where in its lane the expert drives: this many metres left of the lane centre (+ = left of
    # travel, towards the road's centre line in right-hand traffic), everywhere, junction arcs
    # included, ramped in over the route's first LANE_OFFSET_RAMP_M. The lane centre leaves the
    # car 0.84 m to the right curb and 3.5-4.3 m to the left side (the other lane; no traffic),
    # and 88 % of the shipped policy's collision onsets in towns 01 and 03 are boxes on its right
    # (experiments/collisions.py, `side`). 0 = the lane centre. Recovery labels
    # (`data.recovery`, `centre_offset_m`) must decay to the same line.
    lane_offset_m: float = 0.0

    def __post_init__(self):
        for n in ("horizon", "waypoint_spacing", "resolution", "min_route", "max_route",
                  "search_window", "max_deviation", "min_drive", "route_margin", "arc_tangent_scale"):
            if not getattr(self, n) > 0:
                raise ValueError(f"ExpertConfig.{n} must be > 0, got {getattr(self, n)!r}")
        ratio = self.waypoint_spacing / self.resolution
        if abs(ratio - round(ratio)) > 1e-6:
            raise ValueError(f"ExpertConfig.waypoint_spacing={self.waypoint_spacing} must be a multiple "
                             f"of resolution={self.resolution}")
        if self.min_route > self.max_route:
            raise ValueError("ExpertConfig.min_route must be <= max_route")
        if not (self.lateral_noise_m >= 0 and self.lateral_noise_max_m >= 0 and self.lateral_noise_length_m > 0):
            raise ValueError("ExpertConfig: lateral_noise_m and lateral_noise_max_m must be >= 0 and "
                             f"lateral_noise_length_m > 0, got {self.lateral_noise_m}, {self.lateral_noise_max_m}, "
                             f"{self.lateral_noise_length_m}")
        if not self.lateral_noise_fade_m >= 0:
            raise ValueError(f"ExpertConfig.lateral_noise_fade_m must be >= 0, got {self.lateral_noise_fade_m!r}")
        if not abs(self.lane_offset_m) < 1.0:
            raise ValueError(f"ExpertConfig.lane_offset_m must be in (-1, 1) m (the car stays in its lane), "
                             f"got {self.lane_offset_m!r}")

    @property
    def index_step(self) -> int:
        return int(round(self.waypoint_spacing / self.resolution))


class Routes(NamedTuple):
    points: jax.Array  # (B, L, 2) float32, world frame, padded with the last point
    length: jax.Array  # (B,) int32 valid points


class FollowState(NamedTuple):
    env_state: Any  # batched env State
    progress: jax.Array  # (B,) int32 route index of the car's projection
    alive: jax.Array  # (B,) bool
    calls: jax.Array  # (B,) int32 calls done


class CallRecord(NamedTuple):
    rgb: jax.Array  # (B, S, S, 3) uint8 frame at the call
    pose: jax.Array  # (B, 3) pose at the call
    alive: jax.Array  # (B,) bool: the drive is still good at this frame
    waypoints: jax.Array  # (B, H, 2) robot-frame waypoints handed to the env


# ----------------------------------------------------------------------------- host: routes


def plan_route(town, graph: planner.RoadGraph, pose, length_m: float, rng: np.random.Generator,
               cfg: ExpertConfig) -> np.ndarray:
    """A lane-centre polyline (n, 2) from the car's pose, at least `length_m` long, resampled every
    `cfg.resolution` m, starting at the car's projection on its lane."""
    from vanderer_jax.env import towns as towns_mod

    x, y, yaw = (float(v) for v in pose)
    u, v = planner.nearest_directed_edge(graph, (x, y), yaw)
    lane = _lane_of(town, u, v, (x, y))
    # lanes stop short of junctions and turning arcs cut corners: ask the graph for 15 % more
    path = planner.chain_routes(graph, rng, (u, v), 1.15 * length_m + graph_arc_length(graph, u, v),
                                cfg.min_route, cfg.max_route)
    route_fn = getattr(towns_mod, "route_polyline", None)
    if route_fn is not None and hasattr(town, "lane_polylines"):
        poly = np.asarray(route_fn(town, path, lane=lane, step=1.0, arc_tangent_scale=cfg.arc_tangent_scale),
                          np.float64)
    else:
        poly = planner.centreline_route(graph, path)
    # start at the projection of the car onto the first lane (search its first stretch only)
    first = max(2, int(graph_arc_length(graph, u, v) / 0.5) + 50)
    d = np.linalg.norm(poly[:first] - [x, y], axis=-1)
    j = int(np.argmin(d))
    poly = poly[j:]
    if poly.shape[0] < 2:
        raise ValueError("plan_route: degenerate route")
    poly = planner.resample_polyline(poly, cfg.resolution)
    offset = np.zeros(len(poly))  # + = right of the route
    if cfg.lateral_noise_m > 0:
        offset = lateral_noise(len(poly), cfg, rng)
        if cfg.lateral_noise_fade_m > 0 and hasattr(town, "nodes"):
            offset = offset * node_fade(poly, town.nodes, town.node_radius, cfg.lateral_noise_fade_m)
    offset = offset - cfg.lane_offset_m * lane_offset_ramp(len(poly), cfg.resolution)
    if np.any(offset):
        poly = planner.resample_polyline(shift_sideways(poly, offset), cfg.resolution)
    return poly.astype(np.float32)


LANE_OFFSET_RAMP_M = 10.0  # the car starts on the lane centre; the lane offset comes in over this


def lane_offset_ramp(n: int, resolution: float) -> np.ndarray:
    """(n,) in [0, 1] per route point `resolution` m apart: 0 at the start, 1 from LANE_OFFSET_RAMP_M on."""
    return np.clip(np.arange(n) * float(resolution) / LANE_OFFSET_RAMP_M, 0.0, 1.0)


NODE_FADE_MARGIN_M = 2.0  # data.recovery.DISC_MARGIN_M: the disc inside which no lane is matched


def node_fade(poly: np.ndarray, nodes, node_radius, fade_m: float) -> np.ndarray:
    """(n,) in [0, 1] per route point: 0 within a node's radius + NODE_FADE_MARGIN_M, rising
    linearly to 1 over the next `fade_m` metres (the distance to the nearest such disc)."""
    nodes = np.asarray(nodes, np.float64).reshape(-1, 2)
    if not len(nodes):
        return np.ones(len(poly))
    d = np.linalg.norm(np.asarray(poly, np.float64)[:, None] - nodes[None], axis=-1)
    gap = (d - (np.asarray(node_radius, np.float64)[None] + NODE_FADE_MARGIN_M)).min(axis=1)
    return np.clip(gap / float(fade_m), 0.0, 1.0)


def lateral_noise(n: int, cfg: ExpertConfig, rng: np.random.Generator) -> np.ndarray:
    """(n,) lateral offsets for a route sampled every `cfg.resolution` m: an Ornstein-Uhlenbeck
    process in arc length, 0 at the start (the car starts on the lane centre), stationary std
    `lateral_noise_m`, correlation length `lateral_noise_length_m`, clipped to the max."""
    a = np.exp(-cfg.resolution / cfg.lateral_noise_length_m)
    kicks = rng.standard_normal(n) * cfg.lateral_noise_m * np.sqrt(1.0 - a * a)
    x = np.zeros(n)
    for i in range(1, n):
        x[i] = a * x[i - 1] + kicks[i]
    return np.clip(x, -cfg.lateral_noise_max_m, cfg.lateral_noise_max_m)


def shift_sideways(poly: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """`poly` (n, 2) moved `offset` (n,) metres along its right normal (+ = right of travel)."""
    t = np.gradient(poly, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    return poly + offset[:, None] * np.stack([t[:, 1], -t[:, 0]], 1)


def graph_arc_length(graph: planner.RoadGraph, u: int, v: int) -> float:
    for w, ln in graph.successors(u):
        if w == v:
            return ln
    raise ValueError(f"no arc {u}->{v}")


def _lane_of(town, u: int, v: int, xy) -> int:
    """Index (0 = leftmost) of the lane u->v nearest to xy; -1 (rightmost) if unknown."""
    if not hasattr(town, "lanes_between"):
        return -1
    ids = town.lanes_between(u, v)
    if len(ids) <= 1:
        return -1
    d = [np.min(np.linalg.norm(np.asarray(town.lane_polylines[i]) - np.asarray(xy), axis=-1)) for i in ids]
    return int(np.argmin(d))


def plan_routes(town_objs: list, graphs: list, town_index: np.ndarray, poses: np.ndarray,
                length_m: float, rng: np.random.Generator, cfg: ExpertConfig) -> Routes:
    """`Routes` for a batch of start poses (B, 3) in towns `town_objs[town_index[b]]`, cut or
    padded (with each route's last point) to one length that depends on `length_m` only, so every
    batch of a collection reuses one compiled scan."""
    n = int(np.ceil(length_m / cfg.resolution)) + 1
    polys = [plan_route(town_objs[int(ti)], graphs[int(ti)], p, length_m, rng, cfg)[:n]
             for ti, p in zip(np.asarray(town_index), np.asarray(poses))]
    pts = np.stack([np.concatenate([p, np.repeat(p[-1:], n - p.shape[0], 0)]) for p in polys])
    return Routes(jnp.asarray(pts, jnp.float32), jnp.asarray([p.shape[0] for p in polys], jnp.int32))


def route_length_needed(num_calls: int, env_cfg, cfg: ExpertConfig) -> float:
    """Metres of route a drive of `num_calls` calls needs (plus the H waypoints of look-ahead)."""
    per_call = float(env_cfg.cruise_speed) * float(env_cfg.sim_dt) * int(env_cfg.substeps)
    return cfg.route_margin * num_calls * per_call + (cfg.horizon + 2) * cfg.waypoint_spacing


# ----------------------------------------------------------------------------- device: follow


def _world_to_robot(pose, pts):
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    dx = pts[..., 0] - pose[0]
    dy = pts[..., 1] - pose[1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy], -1)


def route_waypoints(points, length, progress, pose, cfg: ExpertConfig):
    """One car: (new progress, waypoints (H, 2) robot frame, distance to the route, points left)."""
    last = length - 1
    idx = jnp.minimum(progress + jnp.arange(cfg.search_window), last)
    d = jnp.linalg.norm(points[idx] - pose[:2], axis=-1)
    j = jnp.argmin(d)
    prog = idx[j]
    wi = jnp.minimum(prog + cfg.index_step * jnp.arange(1, cfg.horizon + 1), last)
    wp = _world_to_robot(pose, points[wi])
    return prog.astype(jnp.int32), wp.astype(jnp.float32), d[j], last - prog


def init_follow(env_state) -> FollowState:
    b = env_state.info["pose"].shape[0]
    return FollowState(env_state, jnp.zeros((b,), jnp.int32), jnp.ones((b,), bool),
                       jnp.zeros((b,), jnp.int32))


def _collision_flag(state) -> jax.Array:
    """Collided during the last call (an onset in any substep) or overlapping now."""
    b = state.info["pose"].shape[:1]
    flag = jnp.zeros(b, bool)
    if "in_collision" in state.info:
        flag = flag | jnp.asarray(state.info["in_collision"]).astype(bool).reshape(b)
    if "collision_onsets" in state.info:
        flag = flag | (jnp.asarray(state.info["collision_onsets"]).reshape(b) > 0)
    return flag


def follow(env, routes: Routes, fstate: FollowState, num_calls: int, cfg: ExpertConfig):
    """`num_calls` policy calls of every car along its route: one `lax.scan`, env step vmapped.

    Returns (new FollowState, CallRecord with a leading (num_calls,) axis)."""
    step = jax.vmap(env.step)
    need = cfg.index_step * cfg.horizon  # route points the look-ahead needs

    def one(fs: FollowState, _):
        st = fs.env_state
        pose = st.info["pose"]
        prog, wp, dev, left = jax.vmap(route_waypoints, (0, 0, 0, 0, None))(
            routes.points, routes.length, fs.progress, pose, cfg)
        ok_now = fs.alive & (left >= need) & (dev <= cfg.max_deviation)
        rec = CallRecord(st.obs["rgb"], pose, ok_now, wp)
        st2 = step(st, wp)
        moved = jnp.linalg.norm(st2.info["pose"][:, :2] - pose[:, :2], axis=-1)
        stalled = (moved < cfg.min_move) & (fs.calls >= cfg.warmup_calls)
        alive = ok_now & ~_collision_flag(st2) & ~stalled
        return FollowState(st2, prog, alive, fs.calls + 1), rec

    return jax.lax.scan(one, fstate, None, length=num_calls)


@functools.partial(jax.jit, static_argnames=("env", "num_calls", "cfg"))
def follow_jit(env, routes: Routes, fstate: FollowState, num_calls: int, cfg: ExpertConfig):
    return follow(env, routes, fstate, num_calls, cfg)


@functools.partial(jax.jit, static_argnames=("env",))
def reset_batch(env, keys):
    return jax.vmap(env.reset)(keys)


@functools.partial(jax.jit, static_argnames=("env",))
def reset_at_batch(env, poses, town_index):
    """Reset every car at its own pose (B, 3) in its own town (B,) (index into env's towns)."""
    if hasattr(env, "num_towns") and env.num_towns == 1:
        return jax.vmap(lambda p: env.reset_at(p, 0))(poses)
    return jax.vmap(env.reset_at)(poses, town_index)


# ----------------------------------------------------------------------------- host: drives


def good_prefix(alive: np.ndarray, cut_before: int) -> np.ndarray:
    """(T, B) alive flags -> (B,) number of frames kept per car: frames before the first bad one,
    minus `cut_before` when a bad one exists (a drive that stayed good keeps all its frames)."""
    alive = np.asarray(alive, bool)
    t = alive.shape[0]
    bad = ~alive
    first_bad = np.where(bad.any(0), bad.argmax(0), t)
    return np.where(first_bad < t, np.maximum(first_bad - cut_before, 0), t)


def cut_drives(frames: np.ndarray, poses: np.ndarray, alive: np.ndarray, cfg: ExpertConfig,
               first_drive_id: int = 0) -> dict[str, np.ndarray]:
    """(T, B, ...) records -> flat arrays of the kept drives: frames, poses, drive, step."""
    keep = good_prefix(alive, cfg.cut_before)
    fr, po, dr, stp = [], [], [], []
    for b in range(alive.shape[1]):
        n = int(keep[b])
        if n < cfg.min_drive:
            continue
        fr.append(frames[:n, b])
        po.append(poses[:n, b])
        dr.append(np.full((n,), first_drive_id + b, np.int32))
        stp.append(np.arange(n, dtype=np.int32))
    if not fr:
        s = frames.shape[2:]
        return {"frames": np.zeros((0,) + s, np.uint8), "poses": np.zeros((0, 3), np.float32),
                "drive": np.zeros((0,), np.int32), "step": np.zeros((0,), np.int32),
                "kept": keep}
    return {"frames": np.concatenate(fr), "poses": np.concatenate(po).astype(np.float32),
            "drive": np.concatenate(dr), "step": np.concatenate(stp), "kept": keep}


def start_poses(town, seed: int, n: int) -> np.ndarray:
    """`n` collision-free lane start poses of `town` for `seed` (the town's own sampler)."""
    return np.asarray(town.start_poses(int(seed), int(n)), np.float32)


def drive_batch(env, town_objs: list, town_index: np.ndarray, poses0: np.ndarray, num_calls: int,
                cfg: ExpertConfig, rng: np.random.Generator, env_cfg=None, chunk_calls: int | None = None,
                graphs: list | None = None, on_chunk=None, deadline: float | None = None):
    """Drive a batch of cars: car b starts at `poses0[b]` in town `town_objs[town_index[b]]`
    (`town_index` indexes the env's towns). Plans every car's route, then drives `num_calls` calls
    in chunks of `chunk_calls` (one compiled scan, reused for every chunk and batch of this
    shape). Returns numpy records (T, B, ...): rgb, pose, alive, and the Routes.

    `on_chunk(calls_done)` is called after every chunk (progress bars). Past `deadline` (a
    `time.time()` value) no new chunk starts: the drives end after the calls done so far."""
    env_cfg = env_cfg if env_cfg is not None else getattr(env, "cfg", None)
    if env_cfg is None:
        raise ValueError("drive_batch: pass env_cfg (the env has no .cfg)")
    town_index = np.asarray(town_index, np.int32)
    poses0 = np.asarray(poses0, np.float32)
    if poses0.ndim != 2 or poses0.shape[1] != 3 or town_index.shape != poses0.shape[:1]:
        raise ValueError(f"drive_batch: poses0 must be (B, 3) and town_index (B,), got {poses0.shape}, "
                         f"{town_index.shape}")
    if town_index.min() < 0 or town_index.max() >= len(town_objs):
        raise ValueError(f"drive_batch: town_index out of range for {len(town_objs)} towns")
    graphs = graphs or [planner.RoadGraph.from_town(t) for t in town_objs]
    need = route_length_needed(num_calls, env_cfg, cfg)
    routes = plan_routes(town_objs, graphs, town_index, poses0, need, rng, cfg)
    st = reset_at_batch(env, jnp.asarray(poses0), jnp.asarray(town_index))
    fs = init_follow(st)
    chunk = num_calls if chunk_calls is None else max(1, min(int(chunk_calls), num_calls))
    recs = []
    done = 0
    while done < num_calls:
        if deadline is not None and done > 0 and time.time() > deadline:
            break
        fs, rec = follow_jit(env, routes, fs, chunk, cfg)
        recs.append(jax.device_get((rec.rgb, rec.pose, rec.alive)))
        done += chunk
        if on_chunk is not None:
            on_chunk(min(done, num_calls))
    rgb = np.concatenate([r[0] for r in recs])[:num_calls]
    pose = np.concatenate([r[1] for r in recs])[:num_calls]
    alive = np.concatenate([r[2] for r in recs])[:num_calls]
    return rgb, pose, alive, routes
