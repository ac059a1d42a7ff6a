"""Coverage metrics on hand-made paths with known answers."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.env import coverage as cov


def _empty(shape=(64, 64), origin=(-10.0, -10.0), valid=None):
    return cov.init_coverage(jnp.array(origin), valid or shape, shape, 4.0)


@jax.jit
def _run_path(state, pts):
    def body(s, seg):
        return cov.update_coverage(s, seg[0], seg[1]), None

    segs = jnp.stack([pts[:-1], pts[1:]], 1)
    return jax.lax.scan(body, state, segs)[0]


def _dense(*corners, step=0.4):
    """A polyline through the corners sampled every `step` metres (as the simulator would)."""
    out = [np.asarray(corners[0], np.float32)]
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.asarray(a, np.float32), np.asarray(b, np.float32)
        n = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        out += [a + (b - a) * (i / n) for i in range(1, n + 1)]
    return jnp.asarray(np.stack(out))


def _brute_cells(pts, origin=(-10.0, -10.0), c=4.0, sub=200):
    """Numpy reference: cells of very finely sampled segments."""
    cells = set()
    pts = np.asarray(pts, np.float64)
    for a, b in zip(pts[:-1], pts[1:]):
        for t in np.linspace(0, 1, sub):
            p = a + t * (b - a)
            cells.add(tuple(np.floor((p - origin) / c).astype(int)))
    return cells


def test_straight_line_along_a_row():
    # 100 m along the middle of one cell row (cells are 4 m, origin x = -10) spans 26 cells
    # unless it starts and ends exactly on grid lines
    s = _run_path(_empty(), _dense((-9.0, 2.0), (91.0, 2.0)))  # 1 m into cell 0 -> 1 m into cell 25
    assert int(s.num_cells) == 26
    np.testing.assert_allclose(float(s.path_length), 100.0, rtol=1e-5)
    s = _run_path(_empty(), _dense((-9.0, 2.0), (89.0, 2.0)))  # cell 0 -> cell 24
    assert int(s.num_cells) == 25
    np.testing.assert_allclose(float(s.path_length), 98.0, rtol=1e-5)
    assert float(cov.area_m2(s)) == 16.0 * 25
    np.testing.assert_allclose(float(cov.apl(s)), 400.0 / 98.0, rtol=1e-5)


def test_l_shaped_path():
    # 40 m east then 40 m north, along cell centres: 11 + 10 cells
    p = _dense((0.0, 0.0), (40.0, 0.0), (40.0, 40.0))
    s = _run_path(_empty(), p)
    assert int(s.num_cells) == 21 == len(_brute_cells(p))
    np.testing.assert_allclose(float(s.path_length), 80.0, rtol=1e-5)
    assert int(s.visited.sum()) == 21


def test_revisits_do_not_count_twice():
    p = _dense((0.0, 0.0), (40.0, 0.0), (0.0, 0.0), (40.0, 0.0))
    s = _run_path(_empty(), p)
    assert int(s.num_cells) == 11
    np.testing.assert_allclose(float(s.path_length), 120.0, rtol=1e-5)
    np.testing.assert_allclose(float(cov.apl(s)), 11 * 16 / 120.0, rtol=1e-5)


def test_zero_path():
    s = _empty()
    assert float(cov.apl(s)) == 0.0 and float(cov.area_m2(s)) == 0.0 and float(cov.pf_percent(s)) == 0.0
    s = cov.mark_point(s, jnp.array([1.0, 1.0]))
    s = _run_path(s, jnp.array([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]))
    assert int(s.num_cells) == 1 and float(s.path_length) == 0.0 and float(cov.apl(s)) == 0.0


def test_long_diagonal_segments_match_brute_force():
    rng = np.random.default_rng(0)
    for _ in range(5):
        pts = rng.uniform(-5, 60, size=(6, 2)).astype(np.float32)
        s = _empty()

        def body(s, seg):
            return cov.update_coverage(s, seg[0], seg[1], max_crossings=20), None

        s = jax.lax.scan(body, s, jnp.stack([pts[:-1], pts[1:]], 1))[0]
        ref = _brute_cells(pts, sub=4000)
        got = {(int(ix), int(iy)) for iy, ix in zip(*np.nonzero(np.asarray(s.visited)))}
        # fine sampling may miss a corner-clipping sliver; the exact traversal never misses
        assert ref <= got and len(got - ref) <= 2
        assert int(s.num_cells) == len(got)


def test_corner_crossing_short_step_marks_the_crossed_cell():
    # a 0.4 m step through a corner region crosses 3 cells
    s = _empty(origin=(0.0, 0.0))
    s = cov.update_coverage(s, jnp.array([3.9, 3.75]), jnp.array([4.2, 4.05]))
    assert int(s.num_cells) == 3


def test_outside_grid_is_not_marked_and_padding_unreachable():
    s = _empty(shape=(16, 16), origin=(0.0, 0.0), valid=(4, 4))
    s = _run_path(s, _dense((2.0, 2.0), (30.0, 2.0)))  # leaves the 16 m town at x = 16
    assert int(s.num_cells) == 4
    np.testing.assert_allclose(float(s.path_length), 28.0, rtol=1e-5)


def test_pf_and_collisions():
    s = _empty()
    assert float(cov.contact_percent(s)) == 0.0
    # one contact that begins in call 2 and lasts into call 3 counts once in PF, 25 steps in contact
    for onsets, contact in [(0, 0), (2, 15), (0, 10), (1, 0)]:
        s = cov.record_call(s, jnp.int32(onsets), jnp.int32(contact), 20)
    assert int(s.collisions) == 3 and int(s.policy_calls) == 4
    assert int(s.contact_steps) == 25 and int(s.sim_steps) == 80
    assert float(cov.pf_percent(s)) == pytest.approx(50.0)
    assert float(cov.contact_percent(s)) == pytest.approx(100.0 * 25 / 80)
    m = cov.metrics(s)
    assert set(m) == {"area_m2", "path_length_m", "apl_m", "collisions", "policy_calls", "pf_percent",
                      "contact_percent"}


def test_grid_for_extent_and_validation():
    o, (ny, nx) = cov.grid_for_extent((-10, 0, 90, 50), 4.0)
    assert tuple(o) == (-10.0, 0.0) and nx == 25 and ny == 13
    with pytest.raises(ValueError, match="extent"):
        cov.grid_for_extent((0, 0, 0, 10))
    with pytest.raises(ValueError, match="exceeds"):
        cov.init_coverage(jnp.zeros(2), (20, 4), (16, 16))
