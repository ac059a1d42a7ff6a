"""Five procedurally generated towns, built deterministically from road-network descriptions.

Conventions (every other env module relies on them):

- World frame: metres, x east, y north, z up. A town covers the square ``[0, extent] x [0, extent]``
  (origin at the LOWER-LEFT corner). The ground is the plane z = 0.
- Yaw: radians, counter-clockwise from +x.
- Traffic is right-handed: a directed lane runs on the right-hand side of its road.
- ``edges`` are undirected road segments; ``lane_edge`` lists the directed lanes (a one-way road
  has lanes in one direction only). A route is a sequence of node indices; consecutive nodes must
  be joined by a lane; `route_polyline` follows the lanes and the turning arcs through junctions.
- ``ground[i, j]`` is the colour of the square ``x in [ox + j*res, ox + (j+1)*res)``,
  ``y in [oy + i*res, oy + (i+1)*res)`` with ``(ox, oy) = ground_origin`` -- row index grows with
  y, so flip it vertically to look at it as an image (``maps.draw_map`` does).

Each town has its own character, as CARLA's: town01 a small town of T-junctions, town02 a smaller
compact one, town03 a large irregular city with a roundabout, town04 a small town inside a long
loop road, town05 a square grid of wide multi-lane roads. Buildings have strongly varied colours
and coarse facade patterns (no detail finer than ~2 VAE latent cells at 128 px); landmarks (trees,
kiosks, statues, billboards) stand at junction corners, so they tell places apart locally.
"""

from __future__ import annotations

import colorsys
import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

TOWN_NAMES = ("town01", "town02", "town03", "town04", "town05")

MAX_TOWN_BOXES = 800  # hard cap per town (mjcf pads every town to this many static boxes)
MAX_COLLIDERS = 1280  # hard cap of collision proxies per town (see Town.collision_boxes)
COLLIDER_CHUNK = 16.0  # long slabs are split into proxies at most this long (MJX broadphase)
COLLIDER_Z = (-1.0, 3.0)  # proxies span this height: taller than the car, so contacts are lateral
GROUND_RES = 0.25  # metres per ground-raster pixel
CURB_HEIGHT = 0.15
CORNER_ROUND = 0.5  # weight factor of the corner curbs' fillets: 1 = circular, 0 = a straight chord
CORNER_CLEARANCE = 0.45  # corner curbs keep a car turning through the junction this far away (m)
CAR_LENGTH, CAR_WIDTH = 4.2, 1.8

# box kinds (Town.box_kind): what a box is, for maps and debugging
KIND_BUILDING, KIND_SIDEWALK, KIND_TRUNK, KIND_CROWN, KIND_KIOSK, KIND_STATUE, KIND_BILLBOARD, \
    KIND_TOWER, KIND_ROOF = range(9)

# facade patterns (Town.box_pattern); the renderer draws them from the hit point's box coordinates
PATTERN_PLAIN, PATTERN_WINDOWS, PATTERN_RIBBONS, PATTERN_COLUMNS, PATTERN_STOREFRONT, \
    PATTERN_PANELS = range(6)
NUM_PATTERNS = 6

# ground colours (RGB uint8)
C_GRASS = (86, 128, 62)
C_SIDEWALK = (170, 166, 158)
C_ASPHALT = (62, 63, 68)
C_WHITE = (225, 225, 220)
C_YELLOW = (222, 180, 40)


# --------------------------------------------------------------------------------------------
# Road-network descriptions
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Road:
    """An undirected road between nodes `a` and `b`, optionally bent through `via` points."""

    a: int
    b: int
    lanes: int = 1  # lanes per direction (two-way) or in total (one-way, from a to b)
    oneway: bool = False
    via: tuple[tuple[float, float], ...] = ()


@dataclass(frozen=True)
class Style:
    """How a town's blocks are filled."""

    height: tuple[float, float] = (6.0, 16.0)  # building height range (m), log-uniform
    width: tuple[float, float] = (10.0, 22.0)  # frontage along the road (m)
    depth: tuple[float, float] = (9.0, 18.0)
    gap: tuple[float, float] = (1.0, 5.0)  # between neighbouring buildings
    setback: tuple[float, float] = (0.5, 3.0)  # from the sidewalk's outer edge
    rows: int = 1  # rows of buildings behind each other along a road
    skip: float = 0.0  # probability of leaving a plot empty (lawn)
    roof_block: float = 0.2  # probability of a smaller block on top
    saturation: tuple[float, float] = (0.35, 0.85)
    value: tuple[float, float] = (0.55, 0.95)
    landmark: float = 0.85  # probability of a landmark at a junction corner
    street_trees: float = 0.0  # trees per metre of sidewalk (both sides)


@dataclass(frozen=True)
class TownSpec:
    name: str
    extent: float
    nodes: tuple[tuple[float, float], ...]
    roads: tuple[Road, ...]
    seed: int
    lane_width: float = 3.5
    sidewalk: float = 3.0
    style: Style = field(default_factory=Style)
    tower_node: int = 0  # the one tower stands at a corner of this junction


def _arc(cx, cy, r, a0_deg, a1_deg, step_m=2.0):
    """Points on a circular arc (exclusive of both ends), angles in degrees."""
    a0, a1 = math.radians(a0_deg), math.radians(a1_deg)
    n = max(2, int(abs(a1 - a0) * r / step_m))
    ts = np.linspace(a0, a1, n + 1)[1:-1]
    return tuple((cx + r * math.cos(t), cy + r * math.sin(t)) for t in ts)


def _spec_town01() -> TownSpec:
    # A small town of T-junctions: an outer rectangle, streets that end on other streets.
    n = ((30, 30), (150, 30), (280, 30), (370, 30),  # 0-3 bottom
         (30, 160), (150, 160), (280, 160), (370, 160),  # 4-7
         (30, 270), (280, 270), (370, 270),  # 8-10
         (30, 370), (280, 370), (370, 370))  # 11-13 top
    e = [(0, 1), (1, 2), (2, 3), (11, 12), (12, 13), (0, 4), (4, 8), (8, 11), (3, 7), (7, 10),
         (10, 13), (1, 5), (4, 5), (5, 6), (6, 7), (2, 6), (8, 9), (9, 10), (9, 12)]
    return TownSpec("town01", 400.0, n, tuple(Road(a, b) for a, b in e), seed=101,
                    style=Style(height=(5.0, 14.0), width=(10.0, 20.0), depth=(9.0, 16.0),
                                gap=(2.0, 7.0), rows=2, skip=0.1),
                    tower_node=5)


def _spec_town02() -> TownSpec:
    # Smaller and compact: short blocks, narrow gaps, low houses packed together.
    n = ((25, 25), (125, 25), (225, 25),
         (25, 115), (125, 115), (225, 115),
         (25, 225), (125, 225), (225, 225))
    e = [(0, 1), (1, 2), (0, 3), (3, 6), (2, 5), (5, 8), (6, 7), (7, 8), (3, 4), (4, 5),
         (1, 4), (4, 7)]
    return TownSpec("town02", 250.0, n, tuple(Road(a, b) for a, b in e), seed=202,
                    sidewalk=2.5,
                    style=Style(height=(5.0, 12.0), width=(7.0, 14.0), depth=(8.0, 12.0),
                                gap=(0.5, 2.5), setback=(0.3, 1.5), rows=2, skip=0.0),
                    tower_node=4)


def _spec_town03() -> TownSpec:
    # A large irregular city: a jittered grid, two diagonals, a wide east-west avenue and a
    # one-way roundabout in the centre.
    xs = (40, 170, 300, 440, 560)
    ys = (40, 170, 300, 440, 560)
    jitter = {(1, 1): (-12, 10), (3, 1): (8, -6), (1, 3): (10, -14), (3, 3): (-10, 12),
              (0, 2): (0, -6), (4, 2): (0, 8), (2, 0): (18, 0), (2, 4): (-16, 0),
              (1, 0): (-10, 0), (3, 4): (14, 0), (0, 3): (0, 10), (4, 1): (0, -14)}
    nodes, idx = [], {}
    for j, y in enumerate(ys):
        for i, x in enumerate(xs):
            if (i, j) == (2, 2):
                continue
            dx, dy = jitter.get((i, j), (0, 0))
            idx[(i, j)] = len(nodes)
            nodes.append((x + dx, y + dy))
    cx, cy, rr = 300.0, 300.0, 30.0
    ring = []
    for k in range(4):  # E, N, W, S ring nodes
        a = math.radians(90 * k)
        ring.append(len(nodes))
        nodes.append((cx + rr * math.cos(a), cy + rr * math.sin(a)))
    roads = []
    avenue = {(0, 2), (1, 2), (3, 2), (4, 2)}
    removed = {((1, 1), (2, 1)), ((3, 3), (3, 4)), ((0, 0), (1, 0))}
    for j in range(5):
        for i in range(5):
            for di, dj in ((1, 0), (0, 1)):
                p, q = (i, j), (i + di, j + dj)
                if q[0] > 4 or q[1] > 4 or (p, q) in removed:
                    continue
                if (2, 2) in (p, q):
                    continue
                lanes = 2 if (dj == 0 and j == 2) else 1
                roads.append(Road(idx[p], idx[q], lanes=lanes))
    # radial roads into the roundabout
    roads.append(Road(idx[(3, 2)], ring[0], lanes=2))
    roads.append(Road(idx[(2, 3)], ring[1]))
    roads.append(Road(idx[(1, 2)], ring[2], lanes=2))
    roads.append(Road(idx[(2, 1)], ring[3]))
    for k in range(4):  # counter-clockwise one-way ring
        roads.append(Road(ring[k], ring[(k + 1) % 4], lanes=2, oneway=True,
                          via=_arc(cx, cy, rr, 90 * k, 90 * (k + 1))))
    roads.append(Road(idx[(0, 0)], idx[(1, 1)]))  # diagonals
    roads.append(Road(idx[(3, 3)], idx[(4, 4)]))
    return TownSpec("town03", 600.0, tuple(nodes), tuple(roads), seed=303,
                    style=Style(height=(10.0, 42.0), width=(14.0, 30.0), depth=(12.0, 22.0),
                                gap=(1.5, 6.0), setback=(0.5, 2.5), rows=2, roof_block=0.25),
                    tower_node=idx[(3, 3)])


def _spec_town04() -> TownSpec:
    # A small town inside a long two-lane loop road with rounded corners, trees along the loop.
    lo, hi, rc = 40.0, 460.0, 80.0
    nodes = [(250, lo), (hi, 250), (250, hi), (lo, 250),  # 0-3 loop nodes S, E, N, W
             (160, 160), (250, 160), (340, 160), (340, 250), (340, 340), (250, 340),
             (160, 340), (160, 250), (250, 250)]  # 4-12 inner town
    def corner(cx, cy, a0, a1):
        return _arc(cx, cy, rc, a0, a1, step_m=4.0)
    loop = [
        Road(0, 1, lanes=2, via=((hi - rc, lo),) + corner(hi - rc, lo + rc, -90, 0) + ((hi, lo + rc),)),
        Road(1, 2, lanes=2, via=((hi, hi - rc),) + corner(hi - rc, hi - rc, 0, 90) + ((hi - rc, hi),)),
        Road(2, 3, lanes=2, via=((lo + rc, hi),) + corner(lo + rc, hi - rc, 90, 180) + ((lo, hi - rc),)),
        Road(3, 0, lanes=2, via=((lo, lo + rc),) + corner(lo + rc, lo + rc, 180, 270) + ((lo + rc, lo),)),
    ]
    inner = [(4, 5), (5, 6), (6, 7), (7, 8), (8, 9), (9, 10), (10, 11), (11, 4), (11, 12),
             (12, 7), (5, 12)]
    links = [(3, 11), (1, 7), (0, 5), (2, 9)]
    roads = tuple(loop) + tuple(Road(a, b) for a, b in inner + links)
    return TownSpec("town04", 500.0, tuple(nodes), roads, seed=404,
                    style=Style(height=(5.0, 13.0), width=(10.0, 18.0), depth=(9.0, 15.0),
                                gap=(2.0, 6.0), skip=0.15, street_trees=0.008),
                    tower_node=12)


def _spec_town05() -> TownSpec:
    # A square grid of wide multi-lane roads, taller buildings.
    g = (40.0, 180.0, 320.0, 460.0)
    nodes = tuple((x, y) for y in g for x in g)
    roads = []
    for j in range(4):
        for i in range(4):
            k = 4 * j + i
            if i < 3:
                roads.append(Road(k, k + 1, lanes=2))
            if j < 3:
                roads.append(Road(k, k + 4, lanes=2))
    return TownSpec("town05", 500.0, nodes, tuple(roads), seed=505, sidewalk=4.0,
                    style=Style(height=(12.0, 36.0), width=(16.0, 32.0), depth=(14.0, 24.0),
                                gap=(2.0, 6.0), setback=(0.5, 2.0), rows=2, roof_block=0.35),
                    tower_node=9)


SPECS = {"town01": _spec_town01, "town02": _spec_town02, "town03": _spec_town03,
         "town04": _spec_town04, "town05": _spec_town05}


# --------------------------------------------------------------------------------------------
# The built town
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Town:
    """A built town: static boxes, road graph, lanes and a ground raster (numpy arrays)."""

    name: str
    extent: float  # side of the square [0, extent]^2, metres; origin at the lower-left corner
    boxes: np.ndarray  # float32 (B, 7): cx, cy, cz, hx, hy, hz, yaw (half sizes, yaw about z)
    box_rgb: np.ndarray  # float32 (B, 3) in [0, 1]
    box_pattern: np.ndarray  # int32 (B,), PATTERN_*
    box_collidable: np.ndarray  # bool (B,)
    box_kind: np.ndarray  # int32 (B,), KIND_*
    # What the car collides with: one low-profile proxy per collidable box (long sidewalk slabs
    # split into pieces <= COLLIDER_CHUNK m), same footprint, spanning z in COLLIDER_Z. MJX's
    # broadphase keeps the pairs nearest by bounding sphere; compact proxies keep that honest.
    collision_boxes: np.ndarray  # float32 (C, 7)
    collision_source: np.ndarray  # int32 (C,) index of the visual box each proxy stands for
    nodes: np.ndarray  # float32 (J, 2) junction positions
    edges: np.ndarray  # int32 (E, 2) undirected roads
    edge_length: np.ndarray  # float32 (E,) length of the road's centre line (node to node)
    edge_lanes: np.ndarray  # int32 (E,) lanes per direction (one-way: total)
    edge_oneway: np.ndarray  # bool (E,)
    edge_halfwidth: np.ndarray  # float32 (E,) asphalt half width
    edge_polylines: list  # list of (n, 2) float32 centre lines from nodes[a] to nodes[b]
    node_radius: np.ndarray  # float32 (J,) junction radius: lanes stop this far from the node
    lane_polylines: list  # list of (n_i, 2) float32 lane centre lines, in driving direction
    lane_edge: np.ndarray  # int32 (L, 2) (from node, to node) of each directed lane
    lane_road: np.ndarray  # int32 (L,) index into edges
    lane_index: np.ndarray  # int32 (L,) 0 = next to the centre line / leftmost, rising rightwards
    lane_width: float
    sidewalk: float
    ground: np.ndarray  # uint8 (R, R, 3); row index grows with y (see module docstring)
    ground_res: float  # metres per pixel
    ground_origin: tuple  # (x, y) of the lower-left corner of pixel (0, 0)

    @property
    def num_boxes(self) -> int:
        return int(self.boxes.shape[0])

    def successors(self, node: int) -> list[int]:
        """Nodes reachable from `node` along one directed lane."""
        return sorted({int(b) for a, b in self.lane_edge if a == node})

    def lanes_between(self, a: int, b: int) -> list[int]:
        """Indices of the directed lanes from node a to node b, leftmost first."""
        ids = [i for i, (p, q) in enumerate(self.lane_edge) if p == a and q == b]
        return sorted(ids, key=lambda i: int(self.lane_index[i]))

    def start_poses(self, seed: int, n: int = 1) -> np.ndarray:
        """`n` start poses [x, y, yaw] (float32 (n, 3)) on lanes, collision-free, deterministic."""
        if n < 1:
            raise ValueError(f"start_poses: n must be >= 1, got {n}")
        rng = np.random.default_rng([int(seed), 7919])
        lengths = np.array([_polyline_length(p) for p in self.lane_polylines])
        usable = np.maximum(lengths - 8.0, 0.0)
        probs = usable / usable.sum()
        out = []
        tries = 0
        while len(out) < n:
            tries += 1
            if tries > 1000 * n:
                raise RuntimeError(f"{self.name}: could not find {n} collision-free start poses")
            lane = int(rng.choice(len(lengths), p=probs))
            s = 4.0 + rng.uniform(0.0, usable[lane])
            p, t = _point_at(self.lane_polylines[lane], s)
            yaw = math.atan2(t[1], t[0])
            if car_collides(self, p[0], p[1], yaw):
                continue
            out.append((p[0], p[1], yaw))
        return np.asarray(out, np.float32)


def get_town(name: str) -> Town:
    """The town called `name` (one of TOWN_NAMES), built once and cached."""
    if name not in SPECS:
        raise ValueError(f"unknown town {name!r}; valid towns: {', '.join(TOWN_NAMES)}")
    return _build_cached(name)


@functools.lru_cache(maxsize=None)
def _build_cached(name: str) -> Town:
    return build_town(SPECS[name]())


# --------------------------------------------------------------------------------------------
# Geometry helpers
# --------------------------------------------------------------------------------------------


def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _cumlen(p: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])


def _point_at(p: np.ndarray, s: float):
    """Point and unit tangent at arclength s along polyline p."""
    c = _cumlen(p)
    s = float(np.clip(s, 0.0, c[-1]))
    i = int(np.clip(np.searchsorted(c, s) - 1, 0, len(p) - 2))
    seg = p[i + 1] - p[i]
    L = max(np.linalg.norm(seg), 1e-9)
    f = (s - c[i]) / L
    return p[i] + f * seg, seg / L


def _resample(p: np.ndarray, step: float) -> np.ndarray:
    c = _cumlen(p)
    n = max(2, int(math.ceil(c[-1] / step)) + 1)
    s = np.linspace(0.0, c[-1], n)
    return np.stack([np.interp(s, c, p[:, 0]), np.interp(s, c, p[:, 1])], 1)


def _trim(p: np.ndarray, s0: float, s1: float, step: float = 1.0) -> np.ndarray:
    c = _cumlen(p)
    n = max(2, int(math.ceil((s1 - s0) / step)) + 1)
    s = np.linspace(s0, s1, n)
    return np.stack([np.interp(s, c, p[:, 0]), np.interp(s, c, p[:, 1])], 1)


def _tangents(p: np.ndarray) -> np.ndarray:
    d = np.gradient(p, axis=0)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)


def _offset(p: np.ndarray, d: float) -> np.ndarray:
    """Offset polyline p by d metres to its right."""
    t = _tangents(p)
    right = np.stack([t[:, 1], -t[:, 0]], 1)
    return p + d * right


# The junction arcs' end tangents / chord: the shape every route and the shipped weights' data use.
ARC_TANGENT_SCALE = 0.9


def _hermite(p0, t0, p1, t1, step=1.0, tangent_scale=ARC_TANGENT_SCALE) -> np.ndarray:
    """Cubic Hermite curve from p0 (heading t0) to p1 (heading t1), endpoints included; the end
    tangents are `tangent_scale` x the chord length (larger: a wider, later turn)."""
    p0, t0, p1, t1 = map(np.asarray, (p0, t0, p1, t1))
    dist = float(np.linalg.norm(p1 - p0))
    k = max(dist, 1e-3) * tangent_scale
    n = max(3, int(math.ceil(dist * 1.3 / step)) + 1)
    u = np.linspace(0.0, 1.0, n)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * k * t0 + h01 * p1 + h11 * k * t1


def box_corners_2d(boxes: np.ndarray) -> np.ndarray:
    """(B, 4, 2) footprint corners of boxes (B, 7)."""
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    hx, hy = boxes[:, 3], boxes[:, 4]
    sx = np.array([1, -1, -1, 1])
    sy = np.array([1, 1, -1, -1])
    lx = hx[:, None] * sx
    ly = hy[:, None] * sy
    x = boxes[:, 0:1] + c[:, None] * lx - s[:, None] * ly
    y = boxes[:, 1:2] + s[:, None] * lx + c[:, None] * ly
    return np.stack([x, y], -1)


def _obb_overlap(a_corners: np.ndarray, b_corners: np.ndarray) -> np.ndarray:
    """Separating-axis test: one quad (4, 2) against many (B, 4, 2) -> bool (B,)."""
    overlap = np.ones(b_corners.shape[0], bool)
    axes = []
    for q in (a_corners[None], b_corners):
        e1 = q[:, 1] - q[:, 0]
        e2 = q[:, 3] - q[:, 0]
        axes += [np.broadcast_to(e1, b_corners[:, 0].shape), np.broadcast_to(e2, b_corners[:, 0].shape)]
    for ax in axes:
        pa = np.einsum("kd,bd->bk", a_corners, ax)
        pb = np.einsum("bkd,bd->bk", b_corners, ax)
        sep = (pa.max(1) < pb.min(1)) | (pb.max(1) < pa.min(1))
        overlap &= ~sep
    return overlap


def car_collides(town: Town, x: float, y: float, yaw: float, margin: float = 0.3) -> bool:
    """Does the car's footprint at (x, y, yaw), grown by `margin`, overlap a collidable box?"""
    car = np.array([[x, y, 0.75, CAR_LENGTH / 2 + margin, CAR_WIDTH / 2 + margin, 0.75, yaw]])
    cc = box_corners_2d(car)[0]
    col = town.collision_boxes
    if len(col) == 0:
        return False
    near = np.linalg.norm(col[:, :2] - [x, y], axis=1) < np.hypot(col[:, 3], col[:, 4]) + 4.0
    if not near.any():
        return False
    return bool(_obb_overlap(cc, box_corners_2d(col[near])).any())


def route_polyline(town: Town, node_path, lane: int = -1, step: float = 1.0,
                   arc_tangent_scale: float = ARC_TANGENT_SCALE) -> np.ndarray:
    """Centre line (n, 2) of a route through `node_path`, following lanes and junction arcs.

    `lane` picks the lane of each road (0 = leftmost, -1 = rightmost; clamped to what a road
    has). The polyline starts where the first lane leaves node_path[0]'s junction and ends where
    the last lane enters node_path[-1]'s junction. Points are ~`step` metres apart. The junction
    arcs are cubic Hermite curves whose end tangents are `arc_tangent_scale` x their chord
    (experiments/turn_clearance.py measures what the scale leaves to the corner curbs).
    """
    path = [int(v) for v in node_path]
    if len(path) < 2:
        raise ValueError("route_polyline: node_path needs at least 2 nodes")
    pieces = []
    prev = None
    for a, b in zip(path[:-1], path[1:]):
        ids = town.lanes_between(a, b)
        if not ids:
            raise ValueError(f"route_polyline: no lane from node {a} to node {b} in {town.name}")
        li = ids[max(0, min(len(ids) - 1, lane if lane >= 0 else len(ids) + lane))]
        pl = town.lane_polylines[li]
        if prev is not None:
            t0 = prev[-1] - prev[-2]
            t1 = pl[1] - pl[0]
            arc = _hermite(prev[-1], t0 / np.linalg.norm(t0), pl[0], t1 / np.linalg.norm(t1), step,
                           arc_tangent_scale)
            pieces.append(arc[1:-1])
        pieces.append(pl)
        prev = pl
    out = np.concatenate(pieces, 0)
    return _resample(out, step).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Builder
# --------------------------------------------------------------------------------------------


class _Occupancy:
    """A coarse boolean grid of used ground, to place buildings without overlaps."""

    def __init__(self, extent: float, res: float = 0.5):
        self.res = res
        self.n = int(math.ceil(extent / res))
        self.grid = np.zeros((self.n, self.n), np.uint8)

    def _px(self, pts):
        return np.round(np.asarray(pts) / self.res * 4).astype(np.int32)  # shift=2

    def line(self, pts, halfwidth):
        cv2.polylines(self.grid, [self._px(pts)], False, 1, thickness=max(1, int(round(2 * halfwidth / self.res))),
                      lineType=cv2.LINE_8, shift=2)

    def disc(self, c, r):
        cv2.circle(self.grid, tuple(int(v) for v in self._px(c)), int(round(r / self.res * 4)), 1, -1,
                   lineType=cv2.LINE_8, shift=2)

    def quad_free(self, corners) -> bool:
        px = corners / self.res
        lo = np.floor(px.min(0)).astype(int) - 1
        hi = np.ceil(px.max(0)).astype(int) + 2
        if lo.min() < 0 or hi.max() > self.n:
            return False
        sub = np.zeros((hi[1] - lo[1], hi[0] - lo[0]), np.uint8)
        cv2.fillConvexPoly(sub, np.round((px - lo) * 4).astype(np.int32), 1, lineType=cv2.LINE_8, shift=2)
        return not np.any(sub & self.grid[lo[1]:hi[1], lo[0]:hi[0]])

    def fill_quad(self, corners):
        cv2.fillConvexPoly(self.grid, self._px(corners), 1, lineType=cv2.LINE_8, shift=2)


def _color(rng, style: Style) -> tuple[float, float, float]:
    h = rng.uniform()
    s = rng.uniform(*style.saturation)
    v = rng.uniform(*style.value)
    return colorsys.hsv_to_rgb(h, s, v)


def _box(cx, cy, cz, hx, hy, hz, yaw):
    return [cx, cy, cz, hx, hy, hz, yaw]


def build_town(spec: TownSpec) -> Town:
    """Build a town from its road-network description (deterministic in spec.seed)."""
    rng = np.random.default_rng(spec.seed)
    st = spec.style
    nodes = np.asarray(spec.nodes, np.float64)
    J = len(nodes)
    lw, sw = spec.lane_width, spec.sidewalk
    E = len(spec.roads)
    deg = np.zeros(J, int)
    for r in spec.roads:
        if not (0 <= r.a < J and 0 <= r.b < J) or r.a == r.b:
            raise ValueError(f"{spec.name}: bad road {r}")
        deg[r.a] += 1
        deg[r.b] += 1
    if (deg < 2).any():
        raise ValueError(f"{spec.name}: nodes {np.nonzero(deg < 2)[0].tolist()} are dead ends")

    halfw = np.array([r.lanes * lw / (2 if r.oneway else 1) for r in spec.roads])
    center = [_resample(np.array([nodes[r.a], *r.via, nodes[r.b]], np.float64), 1.0) for r in spec.roads]
    rad = np.zeros(J)
    for k, r in enumerate(spec.roads):
        for v in (r.a, r.b):
            rad[v] = max(rad[v], halfw[k] + sw + 2.0)
    # roads meeting at a sharp angle need more room: push the junction out until one road's
    # sidewalk clears the other road's asphalt
    for v in range(J):
        dirs = []
        for k, r in enumerate(spec.roads):
            if r.a == v:
                d = center[k][min(3, len(center[k]) - 1)] - center[k][0]
            elif r.b == v:
                d = center[k][max(-4, -len(center[k]))] - center[k][-1]
            else:
                continue
            dirs.append((math.atan2(d[1], d[0]), halfw[k]))
        dirs.sort()
        for i in range(len(dirs)):
            (a0, h0), (a1, h1) = dirs[i], dirs[(i + 1) % len(dirs)]
            g = (a1 - a0) % (2 * math.pi)
            if g < math.radians(85):
                rad[v] = max(rad[v], (h0 + h1 + sw + 1.0) / math.sin(g))

    # trimmed road centre lines and lanes
    trimmed = []
    lane_pl, lane_edge, lane_road, lane_idx = [], [], [], []
    for k, r in enumerate(spec.roads):
        L = _polyline_length(center[k])
        s0, s1 = rad[r.a], L - rad[r.b]
        if s1 - s0 < 8.0:
            raise ValueError(f"{spec.name}: road {r.a}-{r.b} is too short for its junctions")
        tc = _trim(center[k], s0, s1)
        trimmed.append(tc)
        if r.oneway:
            offs = [(i + 0.5 - r.lanes / 2) * lw for i in range(r.lanes)]
            dirs = [(tc, r.a, r.b)]
        else:
            offs = [(i + 0.5) * lw for i in range(r.lanes)]
            dirs = [(tc, r.a, r.b), (tc[::-1].copy(), r.b, r.a)]
        for pl, a, b in dirs:
            for i, o in enumerate(offs):
                lane_pl.append(_offset(pl, o).astype(np.float32))
                lane_edge.append((a, b))
                lane_road.append(k)
                lane_idx.append(i)

    boxes, rgb, pattern, collide, kind = [], [], [], [], []

    def add(b, color, pat, col, kd):
        boxes.append(b)
        rgb.append(color)
        pattern.append(pat)
        collide.append(col)
        kind.append(kd)

    # sidewalk slabs (raised curbs): chunks of each road side between junctions
    occ = _Occupancy(spec.extent)
    for k in range(E):
        occ.line(center[k], halfw[k] + sw - 0.5)  # buildings test a footprint grown by 0.6 m
    for v in range(J):
        occ.disc(nodes[v], rad[v] + 1.0)
    sw_rgb = tuple(c / 255 for c in C_SIDEWALK)
    for k in range(E):
        for side in (1.0, -1.0):
            line = _offset(trimmed[k], side * (halfw[k] + sw / 2))
            for chunk in _straight_chunks(line, tol=0.25):
                a, b = chunk[0], chunk[-1]
                mid = chunk.mean(0)
                d = b - a
                L = float(np.linalg.norm(d))
                yaw = math.atan2(d[1], d[0])
                add(_box(mid[0], mid[1], CURB_HEIGHT / 2, L / 2 + 0.1, sw / 2, CURB_HEIGHT / 2, yaw),
                    sw_rgb, PATTERN_PLAIN, True, KIND_SIDEWALK)
    # corner curbs: close the curb ring of every junction between angularly consecutive roads, so
    # the only openings are where the roads enter (issue #3)
    footprints = [_junction_footprints(v, lane_pl, lane_edge, lane_road, lane_idx, CORNER_CLEARANCE)
                  for v in range(J)]
    corner_boxes = [_box(c[0], c[1], CURB_HEIGHT / 2, hx, sw / 2, CURB_HEIGHT / 2, yaw)
                    for c, hx, yaw in _corner_curbs(spec, nodes, trimmed, halfw, footprints)]
    for b in corner_boxes:
        add(b, sw_rgb, PATTERN_PLAIN, True, KIND_SIDEWALK)
    corner_quads = box_corners_2d(np.asarray(corner_boxes, np.float64).reshape(-1, 7))
    for q in corner_quads:
        occ.fill_quad(q)

    # landmarks at junction corners (and the one tower)
    corners = []  # (node, position, bisector angle, room)
    for v in range(J):
        dirs = []
        for k, r in enumerate(spec.roads):
            if r.a == v:
                d = trimmed[k][0] - nodes[v]
            elif r.b == v:
                d = trimmed[k][-1] - nodes[v]
            else:
                continue
            dirs.append((math.atan2(d[1], d[0]), halfw[k]))
        dirs.sort()
        for i in range(len(dirs)):
            a0, h0 = dirs[i]
            a1, h1 = dirs[(i + 1) % len(dirs)]
            gap = (a1 - a0) % (2 * math.pi)
            if gap < math.radians(50) or gap > math.radians(200):
                continue
            bis = a0 + gap / 2
            corners.append((v, bis, (max(h0, h1) + sw + 1.0) / math.sin(gap / 2), 1.0 / math.sin(gap / 2)))
    order = rng.permutation(len(corners))
    tower_done = False
    used_nodes = set()
    for i in sorted(order, key=lambda i: (corners[i][0] != spec.tower_node, i)):
        v, bis, base, stretch = corners[i]
        u = np.array([math.cos(bis), math.sin(bis)])

        def at(half):  # corner point whose square footprint of this half-size clears both roads
            return nodes[v] + (base + half * stretch * 1.42) * u

        if not tower_done and v == spec.tower_node:
            for extra in (0.0, 2.0, 4.0):  # a little farther back if the corner curb is in the way
                if _place_tower(rng, occ, at(5.0 + extra), bis, add):
                    tower_done = True
                    used_nodes.add(v)
                    break
            continue
        if v in used_nodes or rng.uniform() > st.landmark:
            continue
        if _place_landmark(rng, occ, at, bis, add, st):
            used_nodes.add(v)

    # street trees on sidewalks (collidable trunk, crown above the car)
    if st.street_trees > 0:
        for k in range(E):
            for side in (1.0, -1.0):
                line = _offset(trimmed[k], side * (halfw[k] + sw * 0.7))
                L = _polyline_length(line)
                s = rng.uniform(4, 12)
                while s < L - 4 and len(boxes) < MAX_TOWN_BOXES - 120:
                    p, _ = _point_at(line, s)
                    _add_tree(rng, p, add, scale=rng.uniform(0.8, 1.2))
                    s += rng.exponential(1.0 / st.street_trees) + 10.0

    # buildings lining every road side, rows behind each other
    budget = MAX_TOWN_BOXES - len(boxes)
    sides = [(k, side) for k in range(E) for side in (1.0, -1.0)]
    sides = [sides[i] for i in rng.permutation(len(sides))]
    for row in range(st.rows):
        for k, side in sides:
            base = _offset(trimmed[k], side * (halfw[k] + sw))
            L = _polyline_length(base)
            s = rng.uniform(0.0, 4.0)
            while s < L:
                if budget < 2:
                    break
                w = rng.uniform(*st.width)
                dpt = rng.uniform(*st.depth)
                sb = rng.uniform(*st.setback) + row * (st.depth[1] + 3.0)
                if s + w > L:
                    break
                if rng.uniform() < st.skip:
                    s += w + rng.uniform(*st.gap)
                    continue
                p, t = _point_at(base, s + w / 2)
                nrm = side * np.array([t[1], -t[0]])  # away from the road
                c = p + nrm * (sb + dpt / 2)
                yaw = math.atan2(t[1], t[0])
                b = np.array([c[0], c[1], 0, w / 2, dpt / 2, 0, yaw])
                cq = box_corners_2d(np.array([[c[0], c[1], 0, w / 2 + 0.6, dpt / 2 + 0.6, 0, yaw]]))[0]
                if not occ.quad_free(cq):
                    s += 3.0
                    continue
                occ.fill_quad(cq)
                h = math.exp(rng.uniform(math.log(st.height[0]), math.log(st.height[1])))
                col = _color(rng, st)
                pat = int(rng.choice(NUM_PATTERNS, p=[0.12, 0.28, 0.2, 0.15, 0.15, 0.1]))
                add(_box(b[0], b[1], h / 2, w / 2, dpt / 2, h / 2, yaw), col, pat, True, KIND_BUILDING)
                budget -= 1
                if rng.uniform() < st.roof_block and budget >= 1 and min(w, dpt) > 9:
                    h2 = rng.uniform(0.25, 0.6) * h
                    f = rng.uniform(0.45, 0.75)
                    col2 = _color(rng, st)
                    add(_box(b[0], b[1], h + h2 / 2, f * w / 2, f * dpt / 2, h2 / 2, yaw), col2,
                        int(rng.choice([PATTERN_PLAIN, PATTERN_RIBBONS, PATTERN_WINDOWS])), False, KIND_ROOF)
                    budget -= 1
                s += w + rng.uniform(*st.gap)

    if len(boxes) > MAX_TOWN_BOXES:
        raise AssertionError(f"{spec.name}: {len(boxes)} boxes > {MAX_TOWN_BOXES}")
    boxes_a = np.asarray(boxes, np.float32)
    coll, src = _collision_proxies(boxes_a, np.asarray(collide, bool), np.asarray(kind))
    if len(coll) > MAX_COLLIDERS:
        raise AssertionError(f"{spec.name}: {len(coll)} collision proxies > {MAX_COLLIDERS}")
    ground = _draw_ground(spec, rng, center, trimmed, halfw, rad, nodes, lane_pl, lane_edge, lane_idx,
                          lane_road, corner_quads)
    edges = np.array([(r.a, r.b) for r in spec.roads], np.int32)
    return Town(
        name=spec.name, extent=float(spec.extent), boxes=boxes_a,
        box_rgb=np.clip(np.asarray(rgb, np.float32), 0, 1), box_pattern=np.asarray(pattern, np.int32),
        box_collidable=np.asarray(collide, bool), box_kind=np.asarray(kind, np.int32),
        collision_boxes=coll, collision_source=src,
        nodes=nodes.astype(np.float32), edges=edges,
        edge_length=np.array([_polyline_length(c) for c in center], np.float32),
        edge_lanes=np.array([r.lanes for r in spec.roads], np.int32),
        edge_oneway=np.array([r.oneway for r in spec.roads], bool),
        edge_halfwidth=halfw.astype(np.float32),
        edge_polylines=[c.astype(np.float32) for c in center],
        node_radius=rad.astype(np.float32),
        lane_polylines=lane_pl, lane_edge=np.asarray(lane_edge, np.int32),
        lane_road=np.asarray(lane_road, np.int32), lane_index=np.asarray(lane_idx, np.int32),
        lane_width=float(lw), sidewalk=float(sw),
        ground=ground, ground_res=GROUND_RES, ground_origin=(0.0, 0.0),
    )


def _road_ends(spec, nodes, trimmed, halfw, v):
    """The roads ending at junction v, counter-clockwise: (angle, trimmed end point, outward unit
    tangent, curb centre-line offset) each; the angle is that of the end point seen from the node."""
    ends = []
    for k, r in enumerate(spec.roads):
        for at_a, node in ((True, r.a), (False, r.b)):
            if node != v:
                continue
            tc = trimmed[k] if at_a else trimmed[k][::-1]
            p = tc[0]
            u = tc[min(2, len(tc) - 1)] - tc[0]
            u = u / max(np.linalg.norm(u), 1e-9)
            d = p - nodes[v]
            ends.append((math.atan2(d[1], d[0]), p, u, halfw[k] + spec.sidewalk / 2))
    ends.sort(key=lambda e: e[0])
    return ends


def _corner_curb_ends(spec, nodes, trimmed, halfw, v):
    """The corners of junction v: for each pair of angularly consecutive roads (counter-clockwise
    e0 then e1), (A, h0, B, h1): A the end of e0's left curb centre line (looking away from the
    node), heading h0 into the junction; B the end of e1's right curb centre line, heading h1 away.
    A degree-1 node (a dead end) has one corner, from its road's left curb round to its right one."""
    ends = _road_ends(spec, nodes, trimmed, halfw, v)
    out = []
    for i in range(len(ends)):
        _, p0, u0, o0 = ends[i]
        _, p1, u1, o1 = ends[(i + 1) % len(ends)]
        a = p0 + o0 * np.array([-u0[1], u0[0]])  # left of e0
        b = p1 + o1 * np.array([u1[1], -u1[0]])  # right of e1
        out.append((a, -u0, b, u1))
    return out


def _junction_footprints(v, lane_pl, lane_edge, lane_road, lane_idx, margin):
    """(n, 4, 2) car footprints (grown by `margin`) along every way through junction v that
    `route_polyline` can take (each lane choice, no U-turns), with the lanes' last/first metres."""
    into, out = {}, {}
    for i, (a, b) in enumerate(lane_edge):
        if b == v:
            into.setdefault(int(lane_road[i]), []).append(i)
        if a == v:
            out.setdefault(int(lane_road[i]), []).append(i)
    poses = []
    for ki, li in into.items():
        li = sorted(li, key=lambda i: lane_idx[i])
        for ko, lo in out.items():
            if ko == ki:
                continue
            lo = sorted(lo, key=lambda i: lane_idx[i])
            picks = {(li[min(j, len(li) - 1)], lo[min(j, len(lo) - 1)]) for j in range(max(len(li), len(lo)))}
            picks.add((li[-1], lo[-1]))
            for i_in, i_out in sorted(picks):
                p0 = lane_pl[i_in].astype(np.float64)
                p1 = lane_pl[i_out].astype(np.float64)
                t0, t1 = p0[-1] - p0[-2], p1[1] - p1[0]
                arc = _hermite(p0[-1], t0 / np.linalg.norm(t0), p1[0], t1 / np.linalg.norm(t1), 0.5)
                path = np.concatenate([p0[-6:-1], arc, p1[1:6]], 0)
                tg = np.gradient(path, axis=0)
                yaw = np.arctan2(tg[:, 1], tg[:, 0])
                poses.append(np.stack([path[:, 0], path[:, 1], yaw], 1))
    if not poses:
        return np.zeros((0, 4, 2))
    q = np.concatenate(poses, 0)
    n = len(q)
    cars = np.stack([q[:, 0], q[:, 1], np.zeros(n), np.full(n, CAR_LENGTH / 2 + margin),
                     np.full(n, CAR_WIDTH / 2 + margin), np.zeros(n), q[:, 2]], 1)
    return box_corners_2d(cars)


def _corner_curbs(spec, nodes, trimmed, halfw, footprints):
    """Straight curb pieces (centre, half length, yaw) closing every junction corner.

    Along a corner's curb centre line from A (heading h0) to B (heading h1): a convex corner
    (turning right, between two roads) is rounded by a fillet (a rational quadratic Bezier tangent
    to both curb lines, weight CORNER_ROUND * cos(turn/2); 1 would be a circular arc when
    symmetric), cut into chords of <= 45 degrees; where a car turning through the junction
    (`footprints[v]`, (n, 4, 2)) would touch it, flatter shapes are tried in turn: flatter fillets,
    the chord A-B, the chord pushed back into the block. A reflex corner (turning left: the outside
    of a bend, a T's straight side) is mitred (two straight pieces meeting where the curb lines
    cross, the outer corner filled), so it comes no nearer the traffic than the roads' own curb
    lines; a nearly straight corner is one piece. A dead end (a reflex corner with no usable
    mitre) gets a polygon round the node. Pieces overlap at their joints (no notches)."""
    sw = spec.sidewalk
    out = []

    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]

    def piece(p, q, e0=0.1, e1=0.1):
        d = q - p
        L = float(np.linalg.norm(d))
        if L < 1e-6:
            return []
        t = d / L
        p, q = p - t * e0, q + t * e1
        return [((p + q) / 2, (L + e0 + e1) / 2, math.atan2(t[1], t[0]))]

    def chain(pts, h0, h1):
        """Pieces along the polyline pts, each extended over its joints' outer notches."""
        dirs = [h0] + [(q - p) / max(np.linalg.norm(q - p), 1e-9) for p, q in zip(pts[:-1], pts[1:])] + [h1]
        res = []
        for j in range(len(pts) - 1):
            e = []
            for da, db in ((dirs[j], dirs[j + 1]), (dirs[j + 1], dirs[j + 2])):
                ang = min(abs(math.atan2(cross(da, db), float(da @ db))), math.radians(120))
                e.append(sw / 2 * math.tan(ang / 2) + 0.05)
            res += piece(pts[j], pts[j + 1], e[0], e[1])
        return res

    def clear(pieces, fp):
        if len(fp) == 0:
            return True
        for c, hx, yaw in pieces:
            q = box_corners_2d(np.array([[c[0], c[1], 0, hx, sw / 2, 0, yaw]]))[0]
            if _obb_overlap(q, fp).any():
                return False
        return True

    for v in range(len(nodes)):
        fp = footprints[v]
        if len(fp):  # only footprints near this junction matter
            fp = fp[np.linalg.norm(fp.mean(1) - nodes[v], axis=1) < 60.0]
        for a, h0, b, h1 in _corner_curb_ends(spec, nodes, trimmed, halfw, v):
            turn = math.atan2(cross(h0, h1), float(h0 @ h1))  # > 0: left (reflex corner)
            # intersection X = a + s h0 = b - t h1 of the two curb lines
            m = np.array([[h0[0], h1[0]], [h0[1], h1[1]]])
            st = np.linalg.solve(m, b - a) if abs(float(np.linalg.det(m))) > 1e-6 else None
            reach = 3.0 * float(np.linalg.norm(b - a)) + 3.0 * sw
            ok = st is not None and 0.05 < st[0] < reach and 0.05 < st[1] < reach
            chord = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
            if turn < 0 or abs(turn) < math.radians(8):  # convex or nearly straight
                cands = []
                if ok and abs(turn) >= math.radians(8):
                    x = a + st[0] * h0
                    n = max(1, int(math.ceil(abs(turn) / math.radians(45) - 1e-6)))
                    for f in (CORNER_ROUND, CORNER_ROUND / 2):
                        w = f * math.cos(abs(turn) / 2)
                        tt = np.linspace(0.0, 1.0, 65)[:, None]
                        c0, c1, c2 = (1 - tt) ** 2, 2 * w * tt * (1 - tt), tt ** 2
                        curve = (c0 * a + c1 * x + c2 * b) / (c0 + c1 + c2)
                        cl = _cumlen(curve)
                        idx = [int(np.argmin(np.abs(cl - cl[-1] * j / n))) for j in range(n + 1)]
                        cands.append(chain([curve[i] for i in idx], h0, h1))
                back = np.array([chord[1], -chord[0]])  # right of A->B: away from the junction
                for shift in (0.0, sw / 4, sw / 2, 3 * sw / 4, sw):
                    cands.append(chain([a + shift * back, b + shift * back], h0, h1) if shift else
                                 chain([a, b], h0, h1))
                for c in cands:
                    if clear(c, fp):
                        break
                out += c
            elif ok:  # reflex: mitre at X, outer corner filled
                x = a + st[0] * h0
                e = sw / 2 * math.tan(min(turn, math.radians(120)) / 2)
                out += piece(a, x, 0.1, e) + piece(x, b, e, 0.1)
            else:  # reflex without a usable mitre (a dead end): a polygon round the node
                c = nodes[v]
                r = float(np.linalg.norm(a - c))
                ang0 = math.atan2(*(a - c)[::-1])
                sweep = (math.atan2(*(b - c)[::-1]) - ang0) % (2 * math.pi)
                n = max(2, int(math.ceil(sweep / math.radians(30))))
                pts = [c + r * np.array([math.cos(ang0 + sweep * j / n), math.sin(ang0 + sweep * j / n)])
                       for j in range(n + 1)]
                out += chain(pts, h0, h1)
    return out


def _collision_proxies(boxes, collide, kind):
    """Collision proxies of the collidable boxes: same footprint, z in COLLIDER_Z; sidewalk slabs
    split along their length into pieces no longer than COLLIDER_CHUNK."""
    z0, z1 = COLLIDER_Z
    out, src = [], []
    for i in np.nonzero(collide)[0]:
        cx, cy, _, hx, hy, _, yaw = boxes[i]
        n = max(1, int(math.ceil(2 * hx / COLLIDER_CHUNK))) if kind[i] == KIND_SIDEWALK else 1
        c, s = math.cos(yaw), math.sin(yaw)
        for k in range(n):
            off = -hx + (2 * k + 1) * hx / n
            out.append([cx + c * off, cy + s * off, (z0 + z1) / 2, hx / n, hy, (z1 - z0) / 2, yaw])
            src.append(i)
    return np.asarray(out, np.float32).reshape(-1, 7), np.asarray(src, np.int32)


def _straight_chunks(line: np.ndarray, tol: float) -> list[np.ndarray]:
    """Split a polyline into pieces that deviate less than `tol` from their chords."""
    a, b = line[0], line[-1]
    d = b - a
    L = np.linalg.norm(d)
    if len(line) <= 2 or L < 1e-6:
        return [line]
    nrm = np.array([-d[1], d[0]]) / L
    dev = np.abs((line - a) @ nrm)
    if dev.max() <= tol:
        return [line]
    m = len(line) // 2
    return _straight_chunks(line[: m + 1], tol) + _straight_chunks(line[m:], tol)


def _add_tree(rng, p, add, scale=1.0):
    trunk_h = 2.6 * scale
    add(_box(p[0], p[1], trunk_h / 2, 0.25, 0.25, trunk_h / 2, rng.uniform(0, math.pi / 2)),
        (0.36, 0.25, 0.16), PATTERN_PLAIN, True, KIND_TRUNK)
    r = rng.uniform(1.6, 2.4) * scale
    ch = rng.uniform(2.5, 4.0) * scale
    g = colorsys.hsv_to_rgb(rng.uniform(0.22, 0.36), rng.uniform(0.5, 0.8), rng.uniform(0.35, 0.6))
    add(_box(p[0], p[1], trunk_h + ch / 2 - 0.2, r, r, ch / 2, rng.uniform(0, math.pi / 2)),
        g, PATTERN_PLAIN, False, KIND_CROWN)


def _place_landmark(rng, occ: _Occupancy, at, bis, add, st: Style) -> bool:
    kind = int(rng.choice(4, p=[0.4, 0.25, 0.15, 0.2]))  # trees, kiosk, statue, billboard
    yaw = bis + math.pi / 4
    p = at((5.5, 3.5, 3.0, 3.5)[kind])
    if kind == 0:  # a cluster of 2-3 trees
        n = int(rng.integers(2, 4))
        pts = [p + rng.uniform(-3.5, 3.5, 2) for _ in range(n)]
        q = box_corners_2d(np.array([[p[0], p[1], 0, 5.5, 5.5, 0, 0.0]]))[0]
        if not occ.quad_free(q):
            return False
        occ.fill_quad(q)
        for pt in pts:
            _add_tree(rng, pt, add, scale=rng.uniform(1.0, 1.5))
        return True
    if kind == 1:  # a kiosk: a coloured booth with a contrasting roof
        hx, hy = rng.uniform(1.5, 2.5), rng.uniform(1.2, 2.0)
        q = box_corners_2d(np.array([[p[0], p[1], 0, hx + 1, hy + 1, 0, yaw]]))[0]
        if not occ.quad_free(q):
            return False
        occ.fill_quad(q)
        c1 = colorsys.hsv_to_rgb(rng.uniform(), 0.8, 0.9)
        c2 = colorsys.hsv_to_rgb(rng.uniform(), 0.7, 0.95)
        add(_box(p[0], p[1], 1.3, hx, hy, 1.3, yaw), c1, PATTERN_STOREFRONT, True, KIND_KIOSK)
        add(_box(p[0], p[1], 2.85, hx + 0.5, hy + 0.5, 0.25, yaw), c2, PATTERN_PLAIN, False, KIND_KIOSK)
        return True
    if kind == 2:  # a statue on a plinth
        q = box_corners_2d(np.array([[p[0], p[1], 0, 3.0, 3.0, 0, yaw]]))[0]
        if not occ.quad_free(q):
            return False
        occ.fill_quad(q)
        stone = colorsys.hsv_to_rgb(rng.uniform(0.05, 0.12), 0.15, rng.uniform(0.6, 0.85))
        metal = colorsys.hsv_to_rgb(rng.uniform(0.3, 0.55), 0.5, 0.5)
        add(_box(p[0], p[1], 0.6, 2.0, 2.0, 0.6, yaw), stone, PATTERN_PLAIN, True, KIND_STATUE)
        add(_box(p[0], p[1], 3.7, 0.7, 0.7, 2.5, yaw + 0.3), metal, PATTERN_PLAIN, False, KIND_STATUE)
        return True
    # a billboard on two legs, facing the junction
    w = rng.uniform(4.0, 6.0)
    q = box_corners_2d(np.array([[p[0], p[1], 0, w + 0.5, 1.5, 0, bis + math.pi / 2]]))[0]
    if not occ.quad_free(q):
        return False
    occ.fill_quad(q)
    c = colorsys.hsv_to_rgb(rng.uniform(), 0.9, 0.95)
    add(_box(p[0], p[1], 1.5, 0.3, 0.3, 1.5, bis), (0.3, 0.3, 0.32), PATTERN_PLAIN, True, KIND_BILLBOARD)
    add(_box(p[0], p[1], 4.5, w / 2, 0.25, 1.6, bis + math.pi / 2), c, PATTERN_STOREFRONT, False,
        KIND_BILLBOARD)
    return True


def _place_tower(rng, occ: _Occupancy, p, bis, add) -> bool:
    """The town's one tower: a tall slim shaft with a wide crown, at a junction corner."""
    q = box_corners_2d(np.array([[p[0], p[1], 0, 5.0, 5.0, 0, bis]]))[0]
    if not occ.quad_free(q):
        return False
    occ.fill_quad(q)
    h = rng.uniform(45.0, 60.0)
    shaft = colorsys.hsv_to_rgb(rng.uniform(), 0.25, 0.85)
    top = colorsys.hsv_to_rgb(rng.uniform(), 0.85, 0.9)
    add(_box(p[0], p[1], h / 2, 2.5, 2.5, h / 2, bis), shaft, PATTERN_COLUMNS, True, KIND_TOWER)
    add(_box(p[0], p[1], h + 3.0, 4.5, 4.5, 3.0, bis), top, PATTERN_RIBBONS, False, KIND_TOWER)
    return True


def _draw_ground(spec, rng, center, trimmed, halfw, rad, nodes, lane_pl, lane_edge, lane_idx, lane_road,
                 corner_quads=()):
    res = GROUND_RES
    n = int(math.ceil(spec.extent / res))
    # grass with a little low-frequency variation
    noise = rng.uniform(-1, 1, (max(2, n // 64), max(2, n // 64), 1)).astype(np.float32)
    noise = cv2.resize(noise, (n, n), interpolation=cv2.INTER_CUBIC)[..., None]
    img = np.clip(np.array(C_GRASS, np.float32) * (1.0 + 0.12 * noise), 0, 255).astype(np.uint8)
    img = np.ascontiguousarray(img)

    def px(pts):
        return np.round(np.asarray(pts) / res * 4).astype(np.int32)

    def poly(pts, color, halfwidth):
        cv2.polylines(img, [px(pts)], False, color, thickness=max(1, int(round(2 * halfwidth / res))),
                      lineType=cv2.LINE_AA, shift=2)

    sw = spec.sidewalk
    for k in range(len(center)):
        poly(center[k], C_SIDEWALK, halfw[k] + sw)
    for v in range(len(nodes)):
        cv2.circle(img, tuple(int(x) for x in px(nodes[v])), int(round((rad[v] - 0.5) / res * 4)), C_SIDEWALK, -1,
                   lineType=cv2.LINE_AA, shift=2)
    for k in range(len(center)):
        poly(center[k], C_ASPHALT, halfw[k])
    for v in range(len(nodes)):
        cv2.circle(img, tuple(int(x) for x in px(nodes[v])), int(round(0.8 * rad[v] / res * 4)), C_ASPHALT, -1,
                   lineType=cv2.LINE_AA, shift=2)
    for q in corner_quads:  # the corner curbs (boxes) lie partly over the junction's asphalt disc
        cv2.fillConvexPoly(img, px(q), C_SIDEWALK, lineType=cv2.LINE_AA, shift=2)

    def dashed(pl, color, hw, dash=3.0, gap=5.0):
        c = _cumlen(pl)
        s = 0.0
        while s < c[-1]:
            e = min(s + dash, c[-1])
            m = (c >= s) & (c <= e)
            seg = pl[m]
            if len(seg) >= 2:
                poly(seg, color, hw)
            s = e + gap

    # markings: centre line (yellow, solid) of two-way roads, white dashed lane dividers,
    # white edge lines, stop lines where lanes enter junctions
    for k, r in enumerate(spec.roads):
        tc = trimmed[k]
        if not r.oneway:
            poly(tc, C_YELLOW, 0.15)
        for side in (1.0, -1.0):
            poly(_offset(tc, side * (halfw[k] - 0.4)), C_WHITE, 0.15)
    for i, pl in enumerate(lane_pl):
        k = lane_road[i]
        r = spec.roads[k]
        nl = r.lanes
        if lane_idx[i] < nl - 1:  # divider on this lane's right
            dashed(_offset(pl.astype(np.float64), spec.lane_width / 2), C_WHITE, 0.15)
    for i, pl in enumerate(lane_pl):  # stop lines
        if spec.roads[lane_road[i]].oneway:
            continue
        end, prev = pl[-1].astype(np.float64), pl[-3].astype(np.float64)
        t = (end - prev) / max(np.linalg.norm(end - prev), 1e-9)
        nrm = np.array([t[1], -t[0]])
        hwl = spec.lane_width / 2 - 0.2
        poly(np.array([end - t * 0.6 - nrm * hwl, end - t * 0.6 + nrm * hwl]), C_WHITE, 0.3)
    return img
