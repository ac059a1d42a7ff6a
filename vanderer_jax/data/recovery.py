"""Recovery labels for noise-injected expert data (DART's idea: label a perturbed state with what
the expert would do there, not with what the perturbation made it do).

With `ExpertConfig.lateral_noise_m` the expert follows a route shifted sideways by a smooth random
offset, so the training frames show the car off the lane centre. The car's own future poses,
though, keep drifting with that offset: on the collected data each future waypoint's offset
regresses on the current one with slope 0.88 one call ahead and 0.28 eight calls ahead, with a
residual spread as large as the offset itself (0.28 m), so a policy that imitates them learns to
wander as the noise did. `recovery_futures` keeps each window's along-road progress and replaces
the lateral offset of its future waypoints by the current one decaying towards the lane centre,
o_k = o_0 exp(-s_k / length_m) (s_k: distance driven to waypoint k): the expert's way back.

A window is relabelled when its current pose lies on the open road (a same-direction lane within
MATCH_M, farther than node radius + DISC_MARGIN_M from every junction node). Its waypoints up to
the first one that does not (the way into a junction, where no single lane centre applies) get
the recovered offsets; the later ones keep their driven shape, moved by the last relabelled
waypoint's shift, so that the path stays continuous. Windows that start in a junction keep the
driven poses.
"""

from __future__ import annotations

import math

import numpy as np

MATCH_DEG = 45.0  # a lane counts for a pose if its direction is within this of the pose's heading
MATCH_M = 3.0  # ... and its centre line within this distance
DISC_MARGIN_M = 2.0  # "open road": farther than node radius + this from every junction node
LANE_STEP_M = 0.5  # lane centre lines resampled at this spacing for the nearest-point search
_CHUNK = 200  # poses per nearest-point block (only lane points near the block are compared)
_CELL_M = 40.0  # poses are blocked by grid cells of this size


def lane_points(town):
    """Lanes resampled at LANE_STEP_M: points (P, 2), unit tangents (P, 2), rightmost lane (P,)."""
    from vanderer_jax.env import towns

    pts, tan, right = [], [], []
    for i, pl in enumerate(town.lane_polylines):
        p = towns._resample(np.asarray(pl, np.float64), LANE_STEP_M)
        pts.append(p)
        tan.append(towns._tangents(p))
        rightmost = town.lane_index[i] == town.edge_lanes[town.lane_road[i]] - 1
        right.append(np.full(len(p), bool(rightmost)))
    return np.concatenate(pts), np.concatenate(tan), np.concatenate(right)


def match(xy, head, pts, tan):
    """Nearest same-direction lane point of each pose (xy (n, 2), unit heading (n, 2)): (index or
    -1, distance, offset, heading error in degrees); offset + = right of the lane (along the right
    normal (t_y, -t_x)), error + = heading turned right."""
    n = len(xy)
    idx, dist = np.full(n, -1), np.full(n, np.inf)
    cos_max = math.cos(math.radians(MATCH_DEG))
    # blocks of poses that lie close together (sorted by a coarse grid cell), so that each block's
    # bounding box, and the lane points compared with it, stay small
    cell = np.floor(np.asarray(xy, np.float64) / _CELL_M).astype(np.int64)
    order = np.lexsort((cell[:, 1], cell[:, 0])) if n else np.zeros(0, np.int64)
    for a in range(0, n, _CHUNK):
        rows = order[a:a + _CHUNK]
        q, h = xy[rows], head[rows]
        lo, hi = q.min(0) - MATCH_M - 1.0, q.max(0) + MATCH_M + 1.0
        near = np.flatnonzero(np.all((pts >= lo) & (pts <= hi), axis=1))
        if not len(near):
            continue
        diff = q[:, None] - pts[near][None]
        d = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
        d[h @ tan[near].T < cos_max] = np.inf
        k = d.argmin(1)
        dist[rows] = d[np.arange(len(q)), k]
        idx[rows] = np.where(np.isfinite(dist[rows]), near[k], -1)
    t = tan[np.maximum(idx, 0)]
    rel = xy - pts[np.maximum(idx, 0)]
    offset = rel[:, 0] * t[:, 1] - rel[:, 1] * t[:, 0]
    err = -np.degrees(np.arctan2(t[:, 0] * head[:, 1] - t[:, 1] * head[:, 0], (t * head).sum(1)))
    return idx, dist, offset, err


def near_node(xy: np.ndarray, town, margin_m: float = DISC_MARGIN_M) -> np.ndarray:
    """(n,) bool: the points (n, 2) lie within node radius + `margin_m` of a junction node."""
    nodes, radius = np.asarray(town.nodes, np.float64), np.asarray(town.node_radius, np.float64)
    d = np.linalg.norm(np.asarray(xy, np.float64)[:, None] - nodes[None], axis=-1)
    return np.any(d <= radius + margin_m, axis=1)


def open_road_offsets(poses: np.ndarray, town) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per pose (n, 3): whether it is on the open road with a lane matched, its lane offset (m, +
    = right) and the lane's right normal (n, 2)."""
    pts, tan, _ = lane_points(town)
    xy = np.asarray(poses[:, :2], np.float64)
    head = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], 1).astype(np.float64)
    idx, dist, offset, _ = match(xy, head, pts, tan)
    ok = (idx >= 0) & (dist <= MATCH_M) & ~near_node(xy, town)
    t = tan[np.maximum(idx, 0)]
    return ok, offset, np.stack([t[:, 1], -t[:, 0]], 1)


def near_node_by_town(xy: np.ndarray, town, town_names, margin_m: float = DISC_MARGIN_M) -> np.ndarray:
    """(n,) bool: `near_node` of each point (n, 2) in its own town (`town` (n,) indices into
    `town_names`)."""
    from vanderer_jax.env import towns as towns_mod

    tids = np.asarray(town)
    near = np.zeros(len(tids), bool)
    for tid, name in enumerate(town_names):
        sel = np.nonzero(tids == tid)[0]
        if len(sel):
            near[sel] = near_node(np.asarray(xy)[sel], towns_mod.get_town(name), margin_m)
    return near


def junction_windows(poses, drive, step, town, town_names, index, horizon: int,
                     margin_m: float = DISC_MARGIN_M) -> np.ndarray:
    """(len(index),) bool: the window at each frame of `index` (that frame and its `horizon` later
    frames of the same drive) has a pose within node radius + `margin_m` of a junction node: the
    windows whose labels turn or cross a junction, where the open-road relabelling does not
    apply."""
    poses = np.asarray(poses, np.float64)
    drive, step = np.asarray(drive), np.asarray(step, np.int64)
    index = np.asarray(index, np.int64)
    n = len(poses)
    near = near_node_by_town(poses[:, :2], town, town_names, margin_m)
    k = np.arange(horizon + 1)
    j = np.minimum(index[:, None] + k[None], n - 1)
    same = (drive[j] == drive[index, None]) & (step[j] - step[index, None] == k[None])
    return np.any(near[j] & same, axis=1)


def junction_window_repeat(data, context_frames: int, horizon: int, repeat: int):
    """`window_repeat` with `repeat` at the frames whose window reaches a junction disc, 1 elsewhere,
    and its counts ({"repeat", "windows", "junction_windows", "share"})."""
    return window_repeat(data, context_frames, horizon, junction_repeat=repeat)


TURN_DEG = 30.0  # a label window "turns" when its heading changes by at least this over the horizon


def turn_windows(poses, drive, step, index, horizon: int, min_turn_deg: float = TURN_DEG) -> np.ndarray:
    """(len(index),) bool: the label of the window at each frame of `index` (its `horizon` later
    frames of the same drive) turns: the heading at its last waypoint differs from the frame's by
    at least `min_turn_deg` (either way). Windows that run out of their drive do not count."""
    poses = np.asarray(poses, np.float64)
    drive, step, index = np.asarray(drive), np.asarray(step, np.int64), np.asarray(index, np.int64)
    end = np.minimum(index + horizon, len(poses) - 1)
    whole = (drive[end] == drive[index]) & (step[end] - step[index] == horizon)
    dyaw = np.angle(np.exp(1j * (poses[end, 2] - poses[index, 2])))
    return whole & (np.abs(dyaw) >= math.radians(min_turn_deg))


def window_repeat(data, context_frames: int, horizon: int, junction_repeat: int = 1, turn_repeat: int = 1):
    """(len(data),) int32 `window_repeat` for the policy trainers and a dict of counts for the
    manifest: `junction_repeat` at the frames whose window reaches a junction disc
    (`junction_windows`), `turn_repeat` at those whose label turns (`turn_windows`; a subset of
    the junction windows but for corner discs of the road), the larger where both apply, 1
    elsewhere. The turn repeat tests whether a policy under-turns because the turns hold few of
    the windows; at 3 on the stage-5 data its plans turned no more (experiments/turn_clips.py,
    docs/results.md)."""
    from vanderer_jax.data import dataset as ds

    if junction_repeat < 1 or turn_repeat < 1:
        raise ValueError(f"repeats must be >= 1, got junction {junction_repeat!r}, turn {turn_repeat!r}")
    idx = ds.window_index(data.drive, data.step, context_frames, horizon)
    rep = np.ones(len(data.poses), np.int32)
    info = {"windows": int(idx.size)}
    if junction_repeat > 1:
        near = junction_windows(data.poses, data.drive, data.step, data.town, data.town_names, idx, horizon)
        rep[idx[near]] = junction_repeat
        info.update(repeat=int(junction_repeat), junction_windows=int(near.sum()), share=round(float(near.mean()), 4))
    if turn_repeat > 1:
        turn = turn_windows(data.poses, data.drive, data.step, idx, horizon)
        rep[idx[turn]] = np.maximum(rep[idx[turn]], turn_repeat)
        info.update(turn_repeat=int(turn_repeat), turn_windows=int(turn.sum()), turn_share=round(float(turn.mean()), 4),
                    turn_deg=TURN_DEG)
    return rep, info


def repeat_manifest(info: dict) -> dict:
    """`window_repeat`'s counts as the manifest entries of the repeats it applied:
    {"junction_repeat": {repeat, windows, junction_windows, share}, "turn_repeat": {turn_repeat,
    windows, turn_windows, turn_share, turn_deg}}, each only when that repeat was > 1."""
    out = {}
    if "junction_windows" in info:
        out["junction_repeat"] = {k: info[k] for k in ("repeat", "windows", "junction_windows", "share")}
    if "turn_windows" in info:
        out["turn_repeat"] = {k: info[k] for k in ("turn_repeat", "windows", "turn_windows", "turn_share", "turn_deg")}
    return out


def centre_offset_of(manifest: dict) -> float:
    """The line a collection's expert kept to, as `recovery_futures`' `centre_offset_m` (+ = right
    of the lane centre): -`ExpertConfig.lane_offset_m` from the data manifest's collect settings
    (0 for data collected on the lane centre, or before the field existed)."""
    return -float(manifest.get("collect", {}).get("expert", {}).get("lane_offset_m", 0.0))


def recovery_futures(poses, drive, step, town, town_names, horizon: int, length_m: float, rows=None,
                     centre_offset_m: float = 0.0):
    """(N, horizon + 1, 3) float32: for every frame the poses of its label window (itself first),
    with the future waypoints' lateral offsets replaced by c + (o_0 - c) exp(-s_k / length_m) (see
    the module docstring; c = `centre_offset_m`, the line the expert keeps to, + = right of the
    lane centre: `-ExpertConfig.lane_offset_m`), and (N,) bool: the window was relabelled.
    Frames without `horizon` later frames of the same drive get their window clamped to the
    drive's end (no window index points at them).
    `rows` (R,): only the windows of these frames, (R, horizon + 1, 3) and (R,); the lanes are
    matched only at the poses those windows cover (the same values as the full call's rows)."""
    from vanderer_jax.env import towns as towns_mod

    if not length_m > 0:
        raise ValueError(f"length_m must be > 0, got {length_m!r}")
    poses = np.asarray(poses, np.float64)
    drive, step = np.asarray(drive), np.asarray(step, np.int64)
    n = len(poses)
    rows = np.arange(n) if rows is None else np.asarray(rows, np.int64)
    k = np.arange(horizon + 1)
    j = np.minimum(rows[:, None] + k[None], n - 1)  # (R, H+1)
    need = np.unique(j)
    ok = np.zeros(n, bool)
    offset = np.zeros(n)
    normal = np.zeros((n, 2))
    tids = np.asarray(town)
    for tid, name in enumerate(town_names):
        sel = need[tids[need] == tid]
        if len(sel):
            ok[sel], offset[sel], normal[sel] = open_road_offsets(poses[sel], towns_mod.get_town(name))
    same = (drive[j] == drive[rows, None]) & (step[j] - step[rows, None] == k[None])
    step_len = np.zeros(n)
    step_len[1:] = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.cumsum(step_len)
    dist = s[j] - s[rows, None]  # distance driven from the current pose to each waypoint
    lead = np.cumprod(same & ok[j], axis=1).astype(bool)  # waypoints before the first off-road one
    relabel = lead[:, 0]
    c = float(centre_offset_m)
    shift = np.where(lead, c + (offset[rows, None] - c) * np.exp(-dist / float(length_m)) - offset[j], 0.0)
    vec = shift[..., None] * normal[j]  # (R, H+1, 2) the sideways moves
    last = np.maximum(lead.sum(1) - 1, 0)  # the last relabelled waypoint
    carried = vec[np.arange(len(rows)), last]  # moves the rest of the window along with it
    vec = np.where(lead[..., None], vec, np.where(relabel[:, None, None], carried[:, None], 0.0))
    vec[:, 0] = 0.0  # the current pose is where the car is
    fut = poses[j].copy()
    fut[..., :2] += vec
    return fut.astype(np.float32), relabel


def perturbed_windows(poses, drive, step, town, town_names, index, n: int, horizon: int, length_m: float,
                      rng: np.random.Generator, context_frames: int = 4, yaw_max_deg: float = 30.0,
                      offset_max_m: float = 1.0, centre_offset_m: float = 0.0):
    """Windows of states the expert never drives: the car turned up to `yaw_max_deg` off its
    lane and shifted up to `offset_max_m` sideways (up to touching the right curb), labelled with
    the way back (`recovery_futures` from the perturbed pose, towards `centre_offset_m`). The car
    the policy drives into the curb ends up there, its body turned into it, and a policy that saw
    only the expert's aligned
    views keeps planning along its body, into the curb (experiments/curb_recovery.py).

    From `n` distinct open-road windows of `index` (frames whose windows `recovery_futures`
    relabels): yaw error psi ~ U(-max, max) (+ = turned right) and shift d ~ U(-max, max) (+ =
    right), the resulting offset clipped so that the car's collision stadium (mjcf: radius
    CAR_WIDTH / 2, CAR_LENGTH / 2 - CAR_WIDTH / 2 between the centres) stays clear of a curb at
    lane_width / 2. The context frames (oldest first) carry the perturbation either whole (a car
    sliding along a curb) or ramped in from none at the oldest frame (a car drifting off), half
    each. Returns (frames (n,) the windows' current frames, context poses (n, context_frames, 3)
    to render, ending with the perturbed current pose, futures (n, horizon + 1, 3))."""
    from vanderer_jax.env import towns as towns_mod

    poses = np.asarray(poses, np.float64)
    index = np.asarray(index)
    _, relabel = recovery_futures(poses, drive, step, town, town_names, horizon, length_m, rows=index,
                                  centre_offset_m=centre_offset_m)
    offs = np.arange(-(context_frames - 1), 1)
    ok = np.zeros(len(poses), bool)
    normal = np.zeros((len(poses), 2))
    offset = np.zeros(len(poses))
    need = np.unique(index[:, None] + offs)  # the windows' context poses (lanes matched there only)
    tids = np.asarray(town)
    for tid, name in enumerate(town_names):
        sel = need[tids[need] == tid]
        if len(sel):
            ok[sel], offset[sel], normal[sel] = open_road_offsets(poses[sel], towns_mod.get_town(name))
    cand = index[relabel & np.all(ok[index[:, None] + offs], axis=1)]
    if cand.size == 0:
        raise ValueError("perturbed_windows: no open-road windows to perturb")
    frames = np.sort(rng.choice(cand, size=min(int(n), cand.size), replace=False))
    m = len(frames)
    psi = np.radians(rng.uniform(-yaw_max_deg, yaw_max_deg, m))
    shift = rng.uniform(-offset_max_m, offset_max_m, m)
    width = np.array([towns_mod.get_town(town_names[int(t)]).lane_width for t in np.asarray(town)[frames]])
    r, half = towns_mod.CAR_WIDTH / 2, towns_mod.CAR_LENGTH / 2 - towns_mod.CAR_WIDTH / 2
    limit = width / 2 - r - half * np.abs(np.sin(psi))
    o0 = offset[frames]
    shift = np.clip(o0 + shift, -limit, limit) - o0
    whole = rng.random(m) < 0.5
    ramp = np.where(whole[:, None], 1.0, np.linspace(0.0, 1.0, context_frames)[None])  # (m, C)
    j = frames[:, None] + offs  # (m, C)
    ctx = poses[j].copy()
    ctx[..., :2] += (shift[:, None] * ramp)[..., None] * normal[j]
    ctx[..., 2] -= psi[:, None] * ramp
    # the labels from the perturbed pose: the driven future's progress, the way back from there
    pert = poses.copy()
    pert[frames] = ctx[:, -1]
    fut, _ = recovery_futures(pert, drive, step, town, town_names, horizon, length_m, rows=frames,
                              centre_offset_m=centre_offset_m)
    return frames, ctx.astype(np.float32), fut


def cars_collide(town, poses, margin_m: float = 0.0) -> np.ndarray:
    """(n,) bool: the car's footprint at each pose (n, 3), grown by `margin_m`, overlaps one of the
    town's collidable boxes (`towns.car_collides` per pose)."""
    from vanderer_jax.env import towns as towns_mod

    poses = np.asarray(poses, np.float64)
    return np.array([towns_mod.car_collides(town, x, y, yaw, margin=margin_m) for x, y, yaw in poses], bool)


def draw_clear_perturbation(town, poses, rng: np.random.Generator, yaw_max_deg: float, offset_max_m: float,
                            tries: int, clearance_m: float = 0.1, ramped_half: bool = False):
    """`poses` (C, 3, oldest first) turned by psi ~ U(-yaw_max_deg, yaw_max_deg) and shifted by
    d ~ U(-offset_max_m, offset_max_m) along each pose's right normal, redrawn while the car's
    footprint (grown by `clearance_m`) at one of them overlaps a box. With `ramped_half` half the
    draws ramp the perturbation in from none at the oldest pose. Returns (poses, psi in radians,
    d) or None after `tries` draws."""
    poses = np.asarray(poses, np.float64)
    nrm = np.stack([np.sin(poses[:, 2]), -np.cos(poses[:, 2])], 1)
    whole, ramp_c = np.ones(len(poses)), np.linspace(0.0, 1.0, len(poses))
    for _ in range(tries):
        psi = math.radians(rng.uniform(-yaw_max_deg, yaw_max_deg))
        d = rng.uniform(-offset_max_m, offset_max_m)
        ramp = (whole if rng.random() < 0.5 else ramp_c) if ramped_half else whole
        q = poses.copy()
        q[:, :2] += (d * ramp)[:, None] * nrm
        q[:, 2] -= psi * ramp
        if not cars_collide(town, q, clearance_m).any():
            return q, psi, d
    return None


def junction_perturbed_windows(poses, drive, step, town, town_names, index, n: int, horizon: int,
                               length_m: float, rng: np.random.Generator, context_frames: int = 4,
                               yaw_max_deg: float = 45.0, offset_max_m: float = 1.5,
                               margin_m: float = DISC_MARGIN_M, clearance_m: float = 0.1):
    """Windows of states the expert never drives inside junctions: where `perturbed_windows`
    leaves off. The car at a window whose current pose lies within node radius + `margin_m` of a
    junction node (a turn, a crossing, a hairpin, the roundabout) is turned up to `yaw_max_deg`
    and shifted up to `offset_max_m` sideways off the expert's own path (there is no single lane
    centre to come back to there), and labelled with the way back onto that path: waypoint k of
    the driven future moved along its right normal by d exp(-s_k / length_m) (d: the shift, s_k:
    distance the expert drove to it), the current pose being the perturbed one. A policy that saw
    only the expert's turns has never seen the view of a car that under-turned or swung wide in
    one, and plans on from there into the corner curb (docs/results.md, what the car hits).

    Perturbations whose context poses put the car's footprint (grown by `clearance_m`) on a
    collidable box are redrawn (up to four draws per window, then the window is dropped). The
    context frames carry the perturbation whole or ramped in from none at the oldest frame, half
    each, as `perturbed_windows`. Returns (frames (m,), context poses (m, context_frames, 3),
    futures (m, horizon + 1, 3)), m <= n."""
    from vanderer_jax.env import towns as towns_mod

    if not length_m > 0:
        raise ValueError(f"length_m must be > 0, got {length_m!r}")
    if not 0 < yaw_max_deg < 90 or offset_max_m < 0:
        raise ValueError(f"yaw_max_deg must be in (0, 90) and offset_max_m >= 0, got {yaw_max_deg!r}, {offset_max_m!r}")
    poses = np.asarray(poses, np.float64)
    index = np.asarray(index, np.int64)
    tids = np.asarray(town)
    cand = index[near_node_by_town(poses[index, :2], tids[index], town_names, margin_m)]
    if cand.size == 0:
        raise ValueError("junction_perturbed_windows: no window starts in a junction disc")
    order = rng.permutation(cand)
    offs = np.arange(-(context_frames - 1), 1)
    k = np.arange(horizon + 1)
    frames, ctxs, futs = [], [], []
    town_objs = {tid: towns_mod.get_town(name) for tid, name in enumerate(town_names)}
    for f in order:
        if len(frames) >= n:
            break
        got = draw_clear_perturbation(town_objs[int(tids[f])], poses[f + offs], rng, yaw_max_deg, offset_max_m,
                                      tries=4, clearance_m=clearance_m, ramped_half=True)
        if got is None:
            continue
        ctx, _, d = got
        jf = f + k
        fut = poses[jf].copy()
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fut[:, :2], axis=0), axis=1))])
        fnrm = np.stack([np.sin(fut[:, 2]), -np.cos(fut[:, 2])], 1)
        fut[:, :2] += (d * np.exp(-s / float(length_m)))[:, None] * fnrm
        fut[0] = ctx[-1]
        frames.append(int(f))
        ctxs.append(ctx)
        futs.append(fut)
    if not frames:
        raise ValueError("junction_perturbed_windows: every perturbation put the car on a box")
    o = np.argsort(frames)
    return (np.asarray(frames, np.int64)[o], np.asarray(ctxs, np.float32)[o], np.asarray(futs, np.float32)[o])
