"""Host-side route planning on a town's road graph (the CARLA `BasicAgent` analogue's planner).

The road graph is directed: `nodes (J, 2)` junction positions (metres) and `arcs (A, 2)` (from,
to) node pairs joined by at least one lane in that direction (a two-way road gives two arcs, a
one-way road one), `arc_length (A,)` metres (the road's length). Planning runs Dijkstra over
*arc states* `(prev, cur)` so that a route never makes a U-turn at a junction (a U-turn is allowed
only where there is no other way on). Everything here is numpy + heapq: planning happens
once per route on the host; the route is then followed in JAX (`expert.py`).

Public API
----------
  RoadGraph.from_town(town) / RoadGraph(nodes, arcs, arc_length) / RoadGraph.undirected(...)
  shortest_path(graph, src, dst) -> (node_path, length)       plain Dijkstra (tests, tools)
  random_route(graph, rng, state, min_len, max_len) -> (node_path, length)
  chain_routes(graph, rng, start_edge, total_len, min_len, max_len) -> node_path
  nearest_directed_edge(graph, xy, yaw) -> (u, v)
  resample_polyline(poly, spacing) -> (n, 2)
  polyline_length(poly) -> float
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoadGraph:
    """A directed road graph: `arcs (A, 2)` (from node, to node) a car may drive along, with
    `arc_length (A,)` metres. Parallel lanes of one road are one arc."""

    nodes: np.ndarray  # (J, 2) float
    arcs: np.ndarray  # (A, 2) int
    arc_length: np.ndarray  # (A,) float

    def __post_init__(self):
        nodes = np.asarray(self.nodes, np.float64)
        arcs = np.asarray(self.arcs, np.int64).reshape(-1, 2)
        length = np.asarray(self.arc_length, np.float64).reshape(-1)
        if nodes.ndim != 2 or nodes.shape[1] != 2:
            raise ValueError(f"RoadGraph.nodes must be (J, 2), got {nodes.shape}")
        if length.shape != (arcs.shape[0],):
            raise ValueError(f"RoadGraph.arc_length must be ({arcs.shape[0]},), got {length.shape}")
        if arcs.size and (arcs.min() < 0 or arcs.max() >= nodes.shape[0]):
            raise ValueError("RoadGraph.arcs index nodes out of range")
        if np.any(length <= 0):
            raise ValueError("RoadGraph.arc_length must be > 0")
        best: dict[tuple[int, int], float] = {}
        for (a, b), ln in zip(arcs.tolist(), length.tolist()):
            if a != b:
                best[(a, b)] = min(ln, best.get((a, b), np.inf))
        keys = sorted(best)
        arcs = np.asarray(keys, np.int64).reshape(-1, 2)
        length = np.asarray([best[k] for k in keys], np.float64)
        adj: list[list[tuple[int, float]]] = [[] for _ in range(nodes.shape[0])]
        for (a, b), ln in zip(arcs.tolist(), length.tolist()):
            adj[a].append((b, ln))
        object.__setattr__(self, "nodes", nodes)
        object.__setattr__(self, "arcs", arcs)
        object.__setattr__(self, "arc_length", length)
        object.__setattr__(self, "_adj", adj)

    @staticmethod
    def undirected(nodes, edges, edge_length=None) -> "RoadGraph":
        """Every undirected edge drivable both ways (length defaults to the straight line)."""
        nodes = np.asarray(nodes, np.float64)
        edges = np.asarray(edges, np.int64).reshape(-1, 2)
        if edge_length is None:
            edge_length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=-1)
        edge_length = np.asarray(edge_length, np.float64)
        return RoadGraph(nodes, np.concatenate([edges, edges[:, ::-1]]),
                         np.concatenate([edge_length, edge_length]))

    @staticmethod
    def from_town(town) -> "RoadGraph":
        """The town's directed lanes (`lane_edge`), each as long as its road's `edge_length`
        (one-way roads are drivable one way only); without lanes, its undirected edges."""
        for name in ("nodes", "edges"):
            if not hasattr(town, name):
                raise ValueError(f"town {getattr(town, 'name', town)!r} has no road graph field {name!r}")
        nodes = np.asarray(town.nodes, np.float64)
        edges = np.asarray(town.edges, np.int64)
        length = getattr(town, "edge_length", None)
        if length is None:
            length = np.linalg.norm(nodes[edges[:, 0]] - nodes[edges[:, 1]], axis=-1)
        length = np.asarray(length, np.float64)
        lane_edge = getattr(town, "lane_edge", None)
        lane_road = getattr(town, "lane_road", None)
        if lane_edge is None or lane_road is None:
            return RoadGraph.undirected(nodes, edges, length)
        return RoadGraph(nodes, np.asarray(lane_edge, np.int64), length[np.asarray(lane_road)])

    @property
    def num_nodes(self) -> int:
        return int(self.nodes.shape[0])

    def successors(self, node: int) -> list[tuple[int, float]]:
        return self._adj[node]

    def has_arc(self, a: int, b: int) -> bool:
        return any(v == b for v, _ in self._adj[a])


def shortest_path(graph: RoadGraph, src: int, dst: int) -> tuple[list[int], float]:
    """Plain Dijkstra over the arcs (U-turns allowed). Returns ([src, ..., dst], length); raises if unreachable."""
    _check_node(graph, src)
    _check_node(graph, dst)
    dist = np.full(graph.num_nodes, np.inf)
    prev = np.full(graph.num_nodes, -1, np.int64)
    dist[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        d, u = heapq.heappop(heap)
        if d > dist[u]:
            continue
        if u == dst:
            break
        for v, ln in graph.successors(u):
            nd = d + ln
            if nd < dist[v]:
                dist[v] = nd
                prev[v] = u
                heapq.heappush(heap, (nd, v))
    if not np.isfinite(dist[dst]):
        raise ValueError(f"no route from node {src} to node {dst}")
    path = [dst]
    while path[-1] != src:
        path.append(int(prev[path[-1]]))
    return path[::-1], float(dist[dst])


def _check_node(graph: RoadGraph, n: int) -> None:
    if not 0 <= int(n) < graph.num_nodes:
        raise ValueError(f"node {n} out of range [0, {graph.num_nodes})")


def _directed_dijkstra(graph: RoadGraph, state: tuple[int, int]):
    """Dijkstra over directed states (prev, cur) from `state`, with no U-turns except at dead ends.

    Returns (best distance per node, back-pointer dict over states, best state per node).
    """
    start = (int(state[0]), int(state[1]))
    dist = {start: 0.0}
    back: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    best = np.full(graph.num_nodes, np.inf)
    best_state: dict[int, tuple[int, int]] = {}
    heap = [(0.0, start)]
    while heap:
        d, s = heapq.heappop(heap)
        if d > dist.get(s, np.inf):
            continue
        prev, cur = s
        if d < best[cur]:
            best[cur] = d
            best_state[cur] = s
        nbrs = graph.successors(cur)
        for v, ln in nbrs:
            if v == prev and len(nbrs) > 1:
                continue  # no U-turn unless there is no other way on
            ns = (cur, v)
            nd = d + ln
            if nd < dist.get(ns, np.inf):
                dist[ns] = nd
                back[ns] = s
                heapq.heappush(heap, (nd, ns))
    return best, back, best_state


def _unwind(back, s) -> list[int]:
    path = []
    while s is not None:
        path.append(s[1])
        last = s
        s = back[s]
    path.append(last[0])
    return path[::-1]


def random_route(graph: RoadGraph, rng: np.random.Generator, state: tuple[int, int],
                 min_len: float = 60.0, max_len: float = 300.0) -> tuple[list[int], float]:
    """A shortest route from directed state `state = (prev, cur)` to a random goal node whose
    route length lies in [min_len, max_len] (CARLA's BasicAgent between random waypoints within a
    distance threshold). If no node qualifies, the farthest reachable node within max_len is used,
    or failing that the nearest beyond it. Returns ([prev, cur, ..., goal], length of the part
    from `cur`)."""
    if not 0 < min_len <= max_len:
        raise ValueError(f"random_route: need 0 < min_len <= max_len, got {min_len}, {max_len}")
    best, back, best_state = _directed_dijkstra(graph, state)
    cand = np.flatnonzero((best >= min_len) & (best <= max_len))
    if cand.size == 0:
        finite = np.flatnonzero(np.isfinite(best) & (best > 0))
        if finite.size == 0:
            raise ValueError(f"no node reachable from directed edge {state}")
        inside = finite[best[finite] <= max_len]
        cand = np.array([inside[np.argmax(best[inside])]]) if inside.size else \
            np.array([finite[np.argmin(best[finite])]])
    goal = int(rng.choice(cand))
    path = _unwind(back, best_state[goal])
    return path, float(best[goal])


def chain_routes(graph: RoadGraph, rng: np.random.Generator, start_edge: tuple[int, int],
                 total_len: float, min_len: float = 60.0, max_len: float = 300.0,
                 max_routes: int = 10_000) -> list[int]:
    """Chain random routes (each to a random goal min_len..max_len away) into one long node path
    that starts with the directed edge `start_edge = (u, v)` and is at least `total_len` long."""
    u, v = int(start_edge[0]), int(start_edge[1])
    _check_node(graph, u)
    _check_node(graph, v)
    path = [u, v]
    length = _edge_len(graph, u, v)
    for _ in range(max_routes):
        if length >= total_len:
            return path
        seg, _ = random_route(graph, rng, (path[-2], path[-1]), min_len, max_len)
        # seg = [prev, cur, ...]: drop the two nodes already in the path
        for a, b in zip(seg[1:-1], seg[2:]):
            length += _edge_len(graph, a, b)
        path.extend(seg[2:])
    raise ValueError(f"chain_routes: could not reach {total_len} m in {max_routes} routes")


def _edge_len(graph: RoadGraph, a: int, b: int) -> float:
    for v, ln in graph.successors(a):
        if v == b:
            return ln
    raise ValueError(f"no lane leads from node {a} to node {b}")


def path_length(graph: RoadGraph, path) -> float:
    return float(sum(_edge_len(graph, a, b) for a, b in zip(path[:-1], path[1:])))


def nearest_directed_edge(graph: RoadGraph, xy, yaw: float) -> tuple[int, int]:
    """The arc (u, v) nearest to point `xy` whose direction u->v agrees best with `yaw`
    (straight segments between the nodes; ties within 2 m broken by heading)."""
    p = np.asarray(xy, np.float64)
    a = graph.nodes[graph.arcs[:, 0]]
    b = graph.nodes[graph.arcs[:, 1]]
    ab = b - a
    t = np.clip(np.sum((p - a) * ab, -1) / np.maximum(np.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    d = np.linalg.norm(a + t[:, None] * ab - p, axis=-1)
    heading = np.array([np.cos(yaw), np.sin(yaw)])
    cos = np.sum(ab * heading, -1) / np.maximum(np.linalg.norm(ab, axis=-1), 1e-12)
    score = d - 2.0 * cos + np.where(cos > 0, 0.0, 1e6)
    e = int(np.argmin(score))
    return int(graph.arcs[e, 0]), int(graph.arcs[e, 1])


def polyline_length(poly) -> float:
    p = np.asarray(poly, np.float64)
    return float(np.sum(np.linalg.norm(np.diff(p, axis=0), axis=-1))) if len(p) > 1 else 0.0


def resample_polyline(poly, spacing: float) -> np.ndarray:
    """Points every `spacing` metres of arc length along `poly (n, 2)` (first point kept)."""
    if spacing <= 0:
        raise ValueError(f"resample_polyline: spacing must be > 0, got {spacing}")
    p = np.asarray(poly, np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ValueError(f"resample_polyline: poly must be (n >= 2, 2), got {p.shape}")
    seg = np.linalg.norm(np.diff(p, axis=0), axis=-1)
    keep = np.concatenate([[True], seg > 1e-9])
    p = p[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=-1))])
    q = np.arange(0.0, s[-1] + 1e-9, spacing)
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], -1)


def centreline_route(graph: RoadGraph, path, lane_offset: float = 0.0,
                     corner_radius: float = 0.0) -> np.ndarray:
    """Fallback route polyline through the node positions, shifted `lane_offset` metres to the
    right of the direction of travel (right-hand traffic), corners cut by `corner_radius`.
    Used only when the town provides no `route_polyline` of its own."""
    pts = graph.nodes[np.asarray(path, np.int64)]
    out = []
    n = len(pts)
    for i in range(n):
        if i == 0 or i == n - 1:
            d = pts[min(i + 1, n - 1)] - pts[max(i - 1, 0)]
            d = d / max(np.linalg.norm(d), 1e-9)
            right = np.array([d[1], -d[0]])
            out.append(pts[i] + lane_offset * right)
            continue
        d0 = pts[i] - pts[i - 1]
        d1 = pts[i + 1] - pts[i]
        d0 /= max(np.linalg.norm(d0), 1e-9)
        d1 /= max(np.linalg.norm(d1), 1e-9)
        r0 = np.array([d0[1], -d0[0]])
        r1 = np.array([d1[1], -d1[0]])
        c = pts[i]
        if corner_radius > 0:
            out.append(c - corner_radius * d0 + lane_offset * r0)
            out.append(c + corner_radius * d1 + lane_offset * r1)
        else:
            out.append(c + lane_offset * r0)
            out.append(c + lane_offset * r1)
    return np.asarray(out)
