"""The paper's exploration metrics (DESIGN.md section 3), pure JAX, carried in the env state.

* A top-down grid of `cell_size` x `cell_size` cells (4 m -> 16 m^2). Cell `(iy, ix)` covers
  `x in [ox + ix c, ox + (ix + 1) c)`, `y in [oy + iy c, oy + (iy + 1) c)`, with `origin = (ox, oy)`
  the world-frame corner of the town's grid. Rows are y, columns x.
* Every grid has the same array shape `(GH, GW)` for all towns (padding cells are never reached
  because they lie outside the town; `valid` holds the town's own `(ny, nx)`), so one compile
  serves every town and environments in different towns vmap together.
* `update_coverage(state, prev_xy, xy)` is called at **every simulation step**: it marks every
  cell the straight segment prev_xy -> xy passes through (exactly, by splitting the segment at the
  grid lines it crosses, up to `max_crossings` lines per axis: steps up to about one cell long are
  exact with the default 2; a 8 m/s x 0.05 s step is 0.4 m) and adds the segment length to the path.
  Points outside the grid are not marked (they still count in the path length).
* Area = cell_size^2 x unique cells; APL = area / path length (0 for a zero path);
  PF = 100 x (policy calls during which a new collision began) / policy calls (0 before any call).
* Contact share = 100 x simulation steps that end with the car in collision / simulation steps.
  PF counts a contact once, however long it lasts: a car that grinds along a curb for a whole run
  has one onset and a PF near 0, and only the contact share shows it (docs/results.md, "What the
  car hits"). Both use the env's footprint test.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


class CoverageState(NamedTuple):
    visited: jax.Array  # bool (GH, GW)
    origin: jax.Array  # float32 (2,) world (x, y) of the grid corner
    valid: jax.Array  # int32 (2,) the town's own (ny, nx) <= (GH, GW)
    cell_size: jax.Array  # float32 ()
    num_cells: jax.Array  # int32 () unique visited cells
    path_length: jax.Array  # float32 () metres
    collisions: jax.Array  # int32 () collision onsets (simulation steps where a contact began)
    collision_calls: jax.Array  # int32 () policy calls during which >= 1 collision began
    policy_calls: jax.Array  # int32 ()
    contact_steps: jax.Array  # int32 () simulation steps that ended with the car in collision
    sim_steps: jax.Array  # int32 () simulation steps recorded


def grid_for_extent(extent, cell_size: float = 4.0, margin: float = 0.0):
    """(origin (2,), (ny, nx)) of a grid that covers `extent = (xmin, ymin, xmax, ymax)` (numpy)."""
    xmin, ymin, xmax, ymax = (float(v) for v in extent)
    if not (xmax > xmin and ymax > ymin):
        raise ValueError(f"grid_for_extent: extent must be (xmin, ymin, xmax, ymax), got {extent}")
    if cell_size <= 0:
        raise ValueError(f"grid_for_extent: cell_size must be > 0, got {cell_size}")
    origin = np.array([xmin - margin, ymin - margin], np.float32)
    nx = int(math.ceil((xmax - xmin + 2 * margin) / cell_size))
    ny = int(math.ceil((ymax - ymin + 2 * margin) / cell_size))
    return origin, (ny, nx)


def init_coverage(origin, valid_shape, grid_shape: tuple[int, int], cell_size: float = 4.0
                  ) -> CoverageState:
    """Empty coverage of one town. `grid_shape` is static (the padded shape shared by all towns);
    `origin` and `valid_shape` may be traced (the town's own grid)."""
    gh, gw = (int(v) for v in grid_shape)
    if gh <= 0 or gw <= 0:
        raise ValueError(f"init_coverage: grid_shape must be positive, got {grid_shape}")
    if isinstance(valid_shape, (tuple, list, np.ndarray)) and not isinstance(valid_shape, jax.Array):
        vy, vx = (int(v) for v in valid_shape)
        if vy > gh or vx > gw:
            raise ValueError(f"init_coverage: valid_shape {valid_shape} exceeds grid_shape {grid_shape}")
    z = lambda dt: jnp.zeros((), dt)  # noqa: E731
    return CoverageState(
        visited=jnp.zeros((gh, gw), bool),
        origin=jnp.asarray(origin, jnp.float32).reshape(2),
        valid=jnp.asarray(valid_shape, jnp.int32).reshape(2),
        cell_size=jnp.asarray(cell_size, jnp.float32),
        num_cells=z(jnp.int32), path_length=z(jnp.float32), collisions=z(jnp.int32),
        collision_calls=z(jnp.int32), policy_calls=z(jnp.int32), contact_steps=z(jnp.int32),
        sim_steps=z(jnp.int32))


def cell_of(state: CoverageState, xy: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(iy, ix, inside) of world points (..., 2)."""
    g = jnp.floor((xy - state.origin) / state.cell_size).astype(jnp.int32)
    ix, iy = g[..., 0], g[..., 1]
    gh, gw = state.visited.shape
    inside = ((ix >= 0) & (iy >= 0) & (ix < jnp.minimum(state.valid[1], gw))
              & (iy < jnp.minimum(state.valid[0], gh)))
    return iy, ix, inside


def segment_cells(state: CoverageState, p0: jax.Array, p1: jax.Array, max_crossings: int = 2
                  ) -> jax.Array:
    """Sample points (2 * (2 max_crossings + 1), 2), one inside every cell the segment crosses.

    The segment is split at each x and y grid line it crosses (at most `max_crossings` per axis);
    the midpoints of the pieces (and both end points) lie in exactly the cells it passes through.
    """
    c = state.cell_size
    o = state.origin
    d = p1 - p0
    ts = [jnp.zeros(()), jnp.ones(())]
    for a in range(2):
        q0 = (p0[a] - o[a]) / c
        q1 = (p1[a] - o[a]) / c
        step = jnp.where(d[a] >= 0, 1.0, -1.0)
        # grid lines strictly beyond q0 in the direction of motion
        first = jnp.where(d[a] >= 0, jnp.floor(q0) + 1.0, jnp.ceil(q0) - 1.0)
        k = jnp.arange(max_crossings, dtype=jnp.float32)
        lines = first + step * k
        denom = jnp.where(jnp.abs(q1 - q0) > 1e-12, q1 - q0, 1.0)
        t = (lines - q0) / denom
        ok = (jnp.abs(q1 - q0) > 1e-12) & (t > 0) & (t < 1)
        ts.append(jnp.where(ok, t, 1.0))
    t = jnp.sort(jnp.concatenate([jnp.atleast_1d(x) for x in ts]))
    mids = 0.5 * (t[1:] + t[:-1])
    allt = jnp.concatenate([t, mids])
    return p0 + allt[:, None] * d


def update_coverage(state: CoverageState, prev_xy: jax.Array, xy: jax.Array,
                    max_crossings: int = 2) -> CoverageState:
    """Mark the cells of the step prev_xy -> xy and add its length to the path (see module doc)."""
    prev_xy = jnp.asarray(prev_xy, jnp.float32)
    xy = jnp.asarray(xy, jnp.float32)
    pts = segment_cells(state, prev_xy, xy, max_crossings)
    iy, ix, inside = cell_of(state, pts)
    gh, gw = state.visited.shape
    flat = jnp.where(inside, iy * gw + ix, -1)
    # count each cell once: first occurrence among the sample points, not yet visited
    n = flat.shape[0]
    earlier = jnp.tril(jnp.ones((n, n), bool), -1)
    dup = jnp.any((flat[:, None] == flat[None, :]) & earlier, axis=1)
    iyc = jnp.clip(iy, 0, gh - 1)
    ixc = jnp.clip(ix, 0, gw - 1)
    fresh = inside & ~dup & ~state.visited[iyc, ixc]
    visited = state.visited.at[iyc, ixc].max(inside)
    step_len = jnp.linalg.norm(xy - prev_xy)
    return state._replace(visited=visited,
                          num_cells=state.num_cells + jnp.sum(fresh).astype(jnp.int32),
                          path_length=state.path_length + step_len)


def mark_point(state: CoverageState, xy: jax.Array) -> CoverageState:
    """Mark the cell of a single point (the start pose) without adding path length."""
    return update_coverage(state, xy, xy, max_crossings=1)


def record_call(state: CoverageState, onsets: jax.Array, contact_steps: jax.Array,
                steps: int | jax.Array) -> CoverageState:
    """Close one policy call of `steps` simulation steps: `onsets` collision onsets began during
    it, and `contact_steps` of its steps ended with the car in collision."""
    onsets = jnp.asarray(onsets, jnp.int32)
    return state._replace(collisions=state.collisions + onsets,
                          collision_calls=state.collision_calls + (onsets > 0).astype(jnp.int32),
                          policy_calls=state.policy_calls + 1,
                          contact_steps=state.contact_steps + jnp.asarray(contact_steps, jnp.int32),
                          sim_steps=state.sim_steps + jnp.asarray(steps, jnp.int32))


def area_m2(state: CoverageState) -> jax.Array:
    return state.num_cells.astype(jnp.float32) * state.cell_size ** 2


def apl(state: CoverageState) -> jax.Array:
    """Area per path length (m); 0 when nothing was driven."""
    pl = state.path_length
    return jnp.where(pl > 0, area_m2(state) / jnp.where(pl > 0, pl, 1.0), 0.0)


def pf_percent(state: CoverageState) -> jax.Array:
    """Percentage of policy calls during which a new collision began (0 before any call)."""
    n = state.policy_calls
    return jnp.where(n > 0, 100.0 * state.collision_calls / jnp.maximum(n, 1), 0.0).astype(jnp.float32)


def contact_percent(state: CoverageState) -> jax.Array:
    """Percentage of simulation steps that ended with the car in collision (0 before any step)."""
    n = state.sim_steps
    return jnp.where(n > 0, 100.0 * state.contact_steps / jnp.maximum(n, 1), 0.0).astype(jnp.float32)


def metrics(state: CoverageState) -> dict[str, jax.Array]:
    return {"area_m2": area_m2(state), "path_length_m": state.path_length, "apl_m": apl(state),
            "collisions": state.collisions.astype(jnp.float32),
            "policy_calls": state.policy_calls.astype(jnp.float32),
            "pf_percent": pf_percent(state), "contact_percent": contact_percent(state)}
