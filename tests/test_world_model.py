"""World model: rollout shapes, vmap == loop, the (dx, dy, atan2) action chain, the loss (tiny preset)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.nets.layers import jit_fast_compile

from vanderer_jax import world_model as wm
from vanderer_jax.config import get_preset

TINY = get_preset("tiny")
CFG = TINY.world_model
LS = TINY.vae.latent_shape
H = TINY.policy.horizon


@jit_fast_compile
def _perturb(params, key, scale=0.05):
    leaves, tdef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        tdef, [x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)])


@pytest.fixture(scope="module")
def params():
    # a fresh CDiT predicts eps = 0 (adaLN-Zero); perturb so that actions and context matter
    return _perturb(wm.init_world_model(jax.random.key(0), CFG, LS), jax.random.key(1))


@pytest.fixture(scope="module")
def context():
    return jax.random.normal(jax.random.key(2), (CFG.context_frames,) + LS)


_rollout = jit_fast_compile(wm.rollout, static_argnames=("cfg", "rollout_stride"))
_predict = jit_fast_compile(wm.predict, static_argnames=("cfg",))
_actions = jit_fast_compile(wm.rollout_actions, static_argnames=("rollout_stride",))


def _waypoints(key, n=None):
    shape = (H, 2) if n is None else (n, H, 2)
    d = jax.random.uniform(key, shape, minval=jnp.array([0.0, -3.0]), maxval=jnp.array([6.0, 3.0]))
    return jnp.cumsum(d, axis=-2)


def _numpy_actions(waypoints, stride):
    """Re-derivation with an explicit pose loop (origin, heading 0)."""
    w = np.asarray(waypoints, np.float64)
    px, py, th = 0.0, 0.0, 0.0
    out = []
    for i in range(stride - 1, len(w), stride):
        gx, gy = w[i] - (px, py)
        c, s = np.cos(th), np.sin(th)
        dx, dy = c * gx + s * gy, -s * gx + c * gy
        if np.hypot(gx, gy) > 1e-6:
            out.append((dx, dy, np.arctan2(dy, dx)))
            th = np.arctan2(gy, gx)
        else:
            out.append((dx, dy, 0.0))
        px, py = w[i]
    return np.asarray(out)


@pytest.mark.parametrize("stride", [1, 2, 4, 8])
def test_rollout_actions_match_numpy(stride):
    rng = np.random.default_rng(stride)
    # a winding path, including a U-turn (|dyaw| > pi/2) and a repeated waypoint (zero segment)
    ang = np.cumsum(rng.uniform(-1.4, 1.4, H))
    steps = rng.uniform(1.0, 6.0, H)[:, None] * np.stack([np.cos(ang), np.sin(ang)], -1)
    w = np.cumsum(steps, 0)
    w[5] = w[4]
    got = np.asarray(_actions(jnp.asarray(w, jnp.float32), stride))
    np.testing.assert_allclose(got, _numpy_actions(w, stride), rtol=1e-4, atol=1e-4)
    # batched over candidates
    wb = np.stack([w, w[::-1].copy()])
    gb = np.asarray(_actions(jnp.asarray(wb, jnp.float32), stride))
    np.testing.assert_allclose(gb[1], _numpy_actions(wb[1], stride), rtol=1e-4, atol=1e-4)


def test_rollout_shapes_and_errors(params, context):
    w = _waypoints(jax.random.key(3))
    k = jax.random.key(4)
    out1 = _rollout(params, CFG, context, w, k, rollout_stride=1)
    assert out1.shape == (H,) + LS and bool(jnp.all(jnp.isfinite(out1)))
    outH = _rollout(params, CFG, context, w, k, rollout_stride=H)
    assert outH.shape == (1,) + LS and bool(jnp.all(jnp.isfinite(outH)))
    with pytest.raises(ValueError, match="divisible"):
        wm.rollout(params, CFG, context, w[:7], k, rollout_stride=2)
    with pytest.raises(ValueError, match="context"):
        wm.rollout(params, CFG, context[:3], w, k)


def test_rollout_equals_chain_of_predicts(params, context):
    """The cached per-frame keys/values and the sliding window give what fresh predict calls give."""
    stride = 2
    w = _waypoints(jax.random.key(5))
    k = jax.random.key(6)
    out = _rollout(params, CFG, context, w, k, rollout_stride=stride)
    acts = _actions(w, stride)
    keys = jax.random.split(k, H // stride)
    ctx = context
    for i in range(H // stride):
        pred = _predict(params, CFG, ctx, acts[i], stride, keys[i])
        np.testing.assert_allclose(out[i], pred, rtol=1e-4, atol=1e-4)
        ctx = jnp.concatenate([ctx[1:], pred[None]], 0)
    # and the prediction depends on the action
    other = _predict(params, CFG, context, acts[0] + jnp.array([1.0, -1.0, 0.3]), stride, keys[0])
    assert float(jnp.abs(other - out[0]).max()) > 1e-4


def test_rollout_vmap_over_candidates_equals_loop(params, context):
    n = 3
    ws = _waypoints(jax.random.key(7), n)
    keys = jax.random.split(jax.random.key(8), n)
    f = jit_fast_compile(jax.vmap(lambda w, k: wm.rollout(params, CFG, context, w, k, rollout_stride=1)))
    batched = f(ws, keys)
    assert batched.shape == (n, H) + LS
    for i in range(n):
        np.testing.assert_allclose(batched[i], _rollout(params, CFG, context, ws[i], keys[i], rollout_stride=1),
                                   rtol=1e-4, atol=1e-4)


def test_wm_loss_finite_and_differentiable(params):
    b = 3
    ks = jax.random.split(jax.random.key(9), 5)
    ctx = jax.random.normal(ks[0], (b, CFG.context_frames) + LS)
    act = jax.random.normal(ks[1], (b, 3))
    off = jnp.array([1, 4, 8])
    tgt = jax.random.normal(ks[2], (b,) + LS)
    (loss, aux), g = jit_fast_compile(jax.value_and_grad(lambda p: wm.wm_loss(p, CFG, ctx, act, off, tgt, ks[3]),
                                                has_aux=True))(params)
    assert np.isfinite(float(loss))
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
    with pytest.raises(ValueError, match="offset"):
        wm.wm_loss(params, CFG, ctx, act, off[:2], tgt, ks[3])


@pytest.mark.parametrize("unroll", [False, True])
def test_rollout_differentiable_wrt_waypoints(params, context, unroll):
    import dataclasses

    cfg = dataclasses.replace(CFG, unroll=unroll)
    ks = jax.random.split(jax.random.key(10), 5)
    # gradient of the final latent w.r.t. the waypoints (gradient guidance), with a zero segment
    w = _waypoints(ks[4]).at[3].set(0.0).at[2].set(0.0)

    def final(w):
        return jnp.sum(wm.rollout(params, cfg, context, w, ks[4], rollout_stride=H)[-1] ** 2)

    gw = jit_fast_compile(jax.grad(final))(w)
    assert gw.shape == w.shape and bool(jnp.all(jnp.isfinite(gw)))
    if unroll:  # the same gradient as the scanned rollout's
        ref = jit_fast_compile(jax.grad(lambda w: jnp.sum(
            wm.rollout(params, CFG, context, w, ks[4], rollout_stride=H)[-1] ** 2)))(w)
        np.testing.assert_allclose(np.asarray(gw), np.asarray(ref), rtol=1e-3, atol=1e-5)


def test_bfloat16_rollout_close_to_float32(params, context):
    """compute_dtype='bfloat16' keeps float32 params and outputs, and stays near the float32
    rollout (bf16 has an 8-bit mantissa: ~1e-2 relative per matmul, not compounding)."""
    import dataclasses

    bf = dataclasses.replace(CFG, compute_dtype="bfloat16")
    w = _waypoints(jax.random.key(9))
    k = jax.random.key(10)
    ref = _rollout(params, CFG, context, w, k, rollout_stride=2)
    low = _rollout(params, bf, context, w, k, rollout_stride=2)
    assert low.dtype == jnp.float32 and low.shape == ref.shape
    assert not np.array_equal(np.asarray(low), np.asarray(ref))  # bf16 really ran
    rel = float(jnp.linalg.norm(low - ref) / jnp.linalg.norm(ref))
    assert rel < 0.05, rel


def test_compute_dtype_validated():
    import dataclasses

    with pytest.raises(ValueError, match="compute_dtype"):
        dataclasses.replace(CFG, compute_dtype="float16")


@pytest.mark.parametrize("stride", [1, 2])
def test_unrolled_rollout_equals_scanned(params, context, stride):
    """unroll=True (trace-time loop, real context frames' keys/values kept apart from the
    predicted ones, one joint softmax) computes the scanned rollout's latents, for every
    candidate of a vmap, up to float re-association. Stride 1 runs more steps than there are
    context frames, so the window ends up holding predictions only."""
    import dataclasses

    assert H > CFG.context_frames  # stride 1 slides the last real frame out
    un = dataclasses.replace(CFG, unroll=True)
    ws = jax.vmap(_waypoints)(jax.random.split(jax.random.key(11), 3))
    ks = jax.random.split(jax.random.key(12), 3)
    roll = lambda c: jax.jit(jax.vmap(  # noqa: E731
        lambda w, k: wm.rollout(params, c, context, w, k, rollout_stride=stride)))
    ref = roll(CFG)(ws, ks)
    got = roll(un)(ws, ks)
    assert got.shape == ref.shape == (3, H // stride) + LS
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="unroll"):
        dataclasses.replace(CFG, unroll=1)
