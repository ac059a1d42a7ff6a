"""CEM: convergence, vmap over independent problems, the std floor and non-finite scores."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import cem

DIM, N, R = 16, 64, 8


def _objective(x, target):
    return -jnp.sum(jnp.square(x - target), axis=-1)


def _run(key, target, iters=40, min_std=0.05):
    """A whole CEM optimisation as one scan (the way guidance composes it)."""
    def body(state, k):
        xs = cem.sample(state, k, N)
        return cem.update(state, xs, _objective(xs, target), R, min_std), None

    state, _ = jax.lax.scan(body, cem.init(DIM), jax.random.split(key, iters))
    return state


def test_converges_on_quadratic():
    # the floor keeps the search moving: without it the std collapses before far dims arrive
    target = jax.random.uniform(jax.random.PRNGKey(0), (DIM,), minval=-1.5, maxval=1.5)
    state = jax.jit(_run)(jax.random.PRNGKey(1), target)
    assert float(jnp.max(jnp.abs(state.mean - target))) < 0.08
    assert float(jnp.min(state.std)) >= 0.05 and float(jnp.max(state.std)) < 0.1


def test_vmap_over_problems_equals_single_runs():
    keys = jax.random.split(jax.random.PRNGKey(2), 3)
    targets = jax.random.normal(jax.random.PRNGKey(3), (3, DIM))
    batched = jax.jit(jax.vmap(_run))(keys, targets)
    for i in range(3):
        one = jax.jit(_run)(keys[i], targets[i])
        np.testing.assert_allclose(batched.mean[i], one.mean, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(batched.std[i], one.std, rtol=1e-5, atol=1e-6)


def test_update_picks_top_r_and_floors_std():
    state = cem.init(2)
    xs = jnp.array([[0.0, 0.0], [1.0, 1.0], [1.0, 1.02], [5.0, 5.0], [9.0, 9.0]])
    scores = jnp.array([0.0, 3.0, 2.0, 1.0, -1.0])
    new = cem.update(state, xs, scores, 2, 0.1)
    np.testing.assert_allclose(new.mean, [1.0, 1.01], atol=1e-6)
    np.testing.assert_allclose(new.std, [0.1, 0.1], atol=1e-7)  # elites' std 0 and 0.01 -> floor
    wide = cem.update(state, xs, scores, 4, 0.1)
    np.testing.assert_allclose(wide.mean, xs[:4].mean(0), atol=1e-6)
    np.testing.assert_allclose(wide.std, xs[:4].std(0), atol=1e-6)  # population std


def test_non_finite_scores_are_never_elites():
    state = cem.CEMState(jnp.full((2,), 7.0), jnp.full((2,), 3.0))
    xs = jnp.array([[100.0, 100.0], [1.0, 2.0], [200.0, 0.0], [3.0, 4.0]])
    scores = jnp.array([jnp.inf, 1.0, jnp.nan, -jnp.inf])
    new = cem.update(state, xs, scores, 2, 0.5)  # only one finite score
    np.testing.assert_allclose(new.mean, [1.0, 2.0])
    np.testing.assert_allclose(new.std, [0.5, 0.5])
    none = cem.update(state, xs, jnp.array([jnp.nan, jnp.inf, jnp.inf, jnp.nan]), 2, 0.5)
    np.testing.assert_array_equal(none.mean, state.mean)  # nothing learnt: unchanged
    np.testing.assert_array_equal(none.std, state.std)


def test_sample_init_reset():
    st = cem.init(DIM, init_std=2.0)
    assert st.mean.shape == st.std.shape == (DIM,) and st.mean.dtype == jnp.float32
    xs = cem.sample(cem.CEMState(st.mean + 3.0, st.std), jax.random.PRNGKey(0), 4096)
    assert xs.shape == (4096, DIM)
    np.testing.assert_allclose(xs.mean(0), 3.0, atol=0.15)
    np.testing.assert_allclose(xs.std(0), 2.0, atol=0.15)
    r = cem.reset(cem.CEMState(st.mean + 1, st.std * 0.1))
    np.testing.assert_array_equal(r.mean, 0.0)
    np.testing.assert_array_equal(r.std, 1.0)
    # vmapped over environments: one state and key per environment
    states = jax.vmap(lambda _: cem.init(DIM))(jnp.arange(3))
    draws = jax.vmap(lambda s, k: cem.sample(s, k, 5))(states, jax.random.split(jax.random.PRNGKey(1), 3))
    assert draws.shape == (3, 5, DIM)


def test_argument_errors():
    st = cem.init(4)
    xs = jnp.zeros((6, 4))
    with pytest.raises(ValueError, match="top_r"):
        cem.update(st, xs, jnp.zeros(6), 7, 0.1)
    with pytest.raises(ValueError, match="samples must be"):
        cem.update(st, jnp.zeros((6, 3)), jnp.zeros(6), 2, 0.1)
    with pytest.raises(ValueError, match="scores must be"):
        cem.update(st, xs, jnp.zeros(5), 2, 0.1)
    with pytest.raises(ValueError, match="dim"):
        cem.init(0)
    with pytest.raises(ValueError, match="n must be"):
        cem.sample(st, jax.random.PRNGKey(0), 0)
