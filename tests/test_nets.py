"""Shapes, initialisation and parameter counts of the flax nets (tiny preset; paper counts via eval_shape)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import flax.linen as nn

from vanderer_jax.nets.layers import jit_fast_compile

from vanderer_jax.config import get_preset
from vanderer_jax.nets import cdit as cdit_mod
from vanderer_jax.nets import rnd, vae
from vanderer_jax.nets.context_transformer import context_transformer_from_config
from vanderer_jax.nets.efficientnet import EfficientNetEncoder
from vanderer_jax.nets.layers import attend, attend_parts, count_params, patchify, unpatchify
from vanderer_jax.nets.nomad import nomad_encoder_from_config
from vanderer_jax.nets.unet1d import ConditionalUnet1D, Conv1D, unet_from_config

TINY = get_preset("tiny")
LS = TINY.vae.latent_shape


@jit_fast_compile
def _perturb(params, key, scale=0.05):
    leaves, tdef = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(key, len(leaves))
    return jax.tree_util.tree_unflatten(
        tdef, [x + scale * jax.random.normal(k, x.shape, x.dtype) for x, k in zip(leaves, keys)])


def test_unet_param_count_matches_diffusion_policy():
    # diffusion_policy's ConditionalUnet1D(input_dim=2, global_cond_dim=256, down_dims=[64,128,256],
    # kernel_size=3, n_groups=8, diffusion_step_embed_dim=256, cond_predict_scale=False)
    m = ConditionalUnet1D(2, (64, 128, 256), 3, 8, 256, cond_predict_scale=False)
    shapes = jax.eval_shape(lambda: m.init(jax.random.key(0), jnp.zeros((1, 8, 2)), 0, jnp.zeros((1, 256))))
    assert count_params(shapes) == 3_849_538
    # the paper preset builds exactly this net
    paper = get_preset("paper").policy
    m2 = unet_from_config(paper)
    s2 = jax.eval_shape(lambda: m2.init(jax.random.key(0), jnp.zeros((1, 8, 2)), 0, jnp.zeros((1, paper.width))))
    assert count_params(s2) == 3_849_538


def test_efficientnet_b0_param_count_matches_torchvision_features():
    # torchvision efficientnet_b0: 5,288,548 params, of which the 1000-way classifier is 1,281,000;
    # GroupNorm has the same parameters as BatchNorm. Ours adds Linear(1280 -> encoding_size).
    m = EfficientNetEncoder(1.0, 1.0, 256)
    shapes = jax.eval_shape(lambda: m.init(jax.random.key(0), jnp.zeros((1, 96, 96, 3))))
    assert count_params(shapes) - (1280 * 256 + 256) == 5_288_548 - 1_281_000


@pytest.mark.parametrize("k,stride,pad,transpose", [(5, 1, (2, 2), False), (1, 1, (0, 0), False),
                                                   (3, 2, (1, 1), False), (4, 2, (2, 2), True)])
def test_conv1d_gemm_equals_flax_conv(k, stride, pad, transpose):
    # the UNet's GEMM convolutions compute what nn.Conv / nn.ConvTranspose compute, with the
    # same parameters (shipped weights trained with flax's convolutions load unchanged)
    x = jax.random.normal(jax.random.key(1), (3, 2, 8, 6))
    ours = Conv1D(7, k, stride=stride, padding=pad, transpose=transpose)
    theirs = (nn.ConvTranspose(7, (k,), strides=(stride,), padding=(pad,)) if transpose
              else nn.Conv(7, (k,), strides=(stride,), padding=(pad,)))
    params = jit_fast_compile(theirs.init)(jax.random.key(2), x)
    params = _perturb(params, jax.random.key(3), 0.1)  # a non-zero bias too
    assert jax.tree.map(jnp.shape, jit_fast_compile(ours.init)(jax.random.key(2), x)) == jax.tree.map(jnp.shape, params)
    want = jit_fast_compile(theirs.apply)(params, x)
    got = jit_fast_compile(ours.apply)(params, x)
    assert got.shape == want.shape
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_unet_shapes_and_time_broadcast():
    cfg = TINY.policy
    m = unet_from_config(cfg)
    x = jax.random.normal(jax.random.key(1), (3, cfg.horizon, 2))
    cond = jax.random.normal(jax.random.key(2), (3, cfg.width))
    params = jit_fast_compile(m.init)(jax.random.key(0), x, jnp.zeros((3,), jnp.int32), cond)
    f = jit_fast_compile(lambda p, x, t, c: m.apply(p, x, t, c))
    out = f(params, x, jnp.full((3,), 4, jnp.int32), cond)
    assert out.shape == x.shape and bool(jnp.all(jnp.isfinite(out)))
    np.testing.assert_allclose(f(params, x, jnp.int32(4) + jnp.zeros((3,), jnp.int32), cond), out)


def test_context_transformer_shape():
    cfg = TINY.policy
    m = context_transformer_from_config(cfg)
    lat = jax.random.normal(jax.random.key(0), (2, cfg.context_frames) + LS)
    params = jit_fast_compile(m.init)(jax.random.key(1), lat)
    out = jit_fast_compile(m.apply)(params, lat)
    assert out.shape == (2, cfg.width)
    with pytest.raises(ValueError, match="frames"):
        m.apply(params, lat[:, :3])


def test_patchify_roundtrip():
    x = jax.random.normal(jax.random.key(0), (2, 8, 6, 4))
    p = patchify(x, 2)
    assert p.shape == (2, 12, 16)
    np.testing.assert_array_equal(np.asarray(p[0, 1]), np.asarray(x[0, 0:2, 2:4, :]).reshape(-1))
    np.testing.assert_array_equal(unpatchify(p, 2, 8, 6, 4), x)


def test_vae_encode_decode_shapes_uint8():
    cfg = TINY.vae
    params = vae.init_vae(jax.random.key(0), cfg)
    s = cfg.image_size
    img = jax.random.randint(jax.random.key(1), (2, 3, s, s, 3), 0, 256).astype(jnp.uint8)
    enc = jit_fast_compile(lambda p, i: vae.vae_encode(p, cfg, i))
    z = enc(params, img)
    assert z.shape == (2, 3) + cfg.latent_shape and z.dtype == jnp.float32
    # float input in [0, 1] encodes the same
    np.testing.assert_allclose(enc(params, img.astype(jnp.float32) / 255.0), z, rtol=1e-5, atol=1e-5)
    dec = jit_fast_compile(lambda p, z: vae.vae_decode(p, cfg, z))(params, z)
    assert dec.shape == img.shape and float(dec.min()) >= 0.0 and float(dec.max()) <= 1.0
    loss, aux = jit_fast_compile(lambda p, i, k: vae.vae_loss(p, cfg, i, k))(params, img[0], jax.random.key(2))
    assert np.isfinite(float(loss)) and float(aux["kl"]) >= 0.0
    with pytest.raises(ValueError, match="shape"):
        vae.vae_encode(params, cfg, img[..., :2])


def _attention_numpy(q, k, v, heads, mask=None):
    """Textbook multi-head attention in float64: softmax(q k^T / sqrt(d)) v per head."""
    q, k, v = (np.asarray(a, np.float64) for a in (q, k, v))
    lq, width = q.shape[-2:]
    d = width // heads
    out = np.zeros(q.shape)
    for h in range(heads):
        sl = slice(h * d, (h + 1) * d)
        logits = q[..., sl] @ np.swapaxes(k[..., sl], -1, -2) / np.sqrt(d)
        if mask is not None:
            logits = np.where(mask[..., None, :], logits, -np.inf)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        out[..., sl] = (w / w.sum(-1, keepdims=True)) @ v[..., sl]
    return out


def test_attention_against_numpy():
    # attend (self / masked) and attend_parts (one softmax over several key sets, one of them
    # shared across a vmapped batch, as the unrolled world-model rollout calls it)
    ks = jax.random.split(jax.random.key(3), 6)
    q = 2.0 * jax.random.normal(ks[0], (3, 5, 8))
    k = 2.0 * jax.random.normal(ks[1], (3, 7, 8))
    v = jax.random.normal(ks[2], (3, 7, 8))
    np.testing.assert_allclose(attend(q, k, v, 2), _attention_numpy(q, k, v, 2), rtol=1e-5, atol=1e-6)
    mask = jnp.arange(7)[None, :] < jnp.array([[7], [3], [1]])
    np.testing.assert_allclose(attend(q, k, v, 2, mask), _attention_numpy(q, k, v, 2, np.asarray(mask)),
                               rtol=1e-5, atol=1e-6)
    k_shared, v_shared = jax.random.normal(ks[3], (4, 8)), jax.random.normal(ks[4], (4, 8))
    parts = jax.vmap(lambda qi, ki, vi: attend_parts(qi, [(k_shared, v_shared), (ki, vi)], 4))(q, k, v)
    cat = lambda a, b: np.concatenate([np.broadcast_to(a, (3,) + a.shape), b], axis=1)  # noqa: E731
    np.testing.assert_allclose(parts, _attention_numpy(q, cat(np.asarray(k_shared), np.asarray(k)),
                                                       cat(np.asarray(v_shared), np.asarray(v)), 4),
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="mask"):
        attend_parts(q, [(k, v), (k, v)], 2, mask)


def test_cdit_fresh_predicts_zero_and_kv_reuse():
    cfg = TINY.world_model
    m = cdit_mod.cdit_from_config(cfg, LS)
    f = cfg.context_frames
    ks = jax.random.split(jax.random.key(0), 4)
    x = jax.random.normal(ks[0], (2,) + LS)
    ctx = jax.random.normal(ks[1], (2, f) + LS)
    act = jax.random.normal(ks[2], (2, 3))
    t = jnp.array([3, 70], jnp.int32)
    off = jnp.array([1.0, 4.0])
    params = jit_fast_compile(m.init)(ks[3], x, t, ctx, act, off)
    ap = jit_fast_compile(m.apply, static_argnames=("method",))
    out = ap(params, x, t, ctx, act, off)
    assert out.shape == x.shape
    assert bool(jnp.all(out == 0.0)), "adaLN-Zero + zero final layer: a fresh CDiT predicts exactly 0"

    # with non-zero weights: per-frame kv -> window kv -> denoise equals the one-shot call
    p2 = _perturb(params, jax.random.key(5))
    fkv = ap(p2, ctx, method=cdit_mod.CDiT.frame_kv)
    L = (LS[0] // cfg.patch_size) * (LS[1] // cfg.patch_size)
    assert fkv.shape == (2, f, cfg.depth, 2, L, cfg.width)
    kv = ap(p2, fkv, method=cdit_mod.CDiT.window_kv)
    assert kv.shape == (2, cfg.depth, 2, f * L, cfg.width)
    np.testing.assert_allclose(kv, ap(p2, ctx, method=cdit_mod.CDiT.encode_context), rtol=1e-6)
    eps = ap(p2, x, t, kv, act, off, method=cdit_mod.CDiT.denoise)
    np.testing.assert_allclose(eps, ap(p2, x, t, ctx, act, off), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(eps).max()) > 0
    # the frame slot matters: swapping two context frames changes the prediction
    eps_swapped = ap(p2, x, t, ctx[:, ::-1], act, off)
    assert float(jnp.abs(eps_swapped - eps).max()) > 1e-4


def test_nomad_encoder_shape():
    cfg = TINY.nomad
    m = nomad_encoder_from_config(cfg)
    s = cfg.image_size
    frames = jax.random.uniform(jax.random.key(0), (2, cfg.context_frames, s, s, 3))
    params = jit_fast_compile(m.init)(jax.random.key(1), frames)
    out = jit_fast_compile(m.apply)(params, frames)
    assert out.shape == (2, cfg.encoding_size) and bool(jnp.all(jnp.isfinite(out)))


def test_rnd_error_and_loss():
    params = rnd.init_rnd(jax.random.key(0), LS)
    lat = jax.random.normal(jax.random.key(1), (2, 3) + LS)

    @jit_fast_compile
    def run(params, lat):
        err = rnd.rnd_error(params, lat)
        err3 = rnd.rnd_error(params.target, params.predictor, lat)
        # the loss trains the predictor only; one SGD step lowers the error on the batch
        g = jax.grad(rnd.rnd_loss)(params.predictor, params.target, lat[0])
        pred = jax.tree_util.tree_map(lambda p, d: p - 1e-3 * d, params.predictor, g)
        before = rnd.rnd_loss(params.predictor, params.target, lat[0])
        after = rnd.rnd_loss(pred, params.target, lat[0])
        masked = rnd.rnd_loss(params.predictor, params.target, lat[0], jnp.array([True, False, False]))
        return err, err3, g, before, after, masked

    err, err3, g, before, after, masked = run(params, lat)
    assert err.shape == (2, 3) and bool(jnp.all(err > 0))
    np.testing.assert_allclose(err3, err)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(g))
    assert float(after) < float(before)
    np.testing.assert_allclose(masked, err[0, 0], rtol=1e-6)


@pytest.mark.parametrize("k,s", [(3, 1), (3, 2), (5, 1), (5, 2)])
def test_depthwise_conv_equals_grouped_lax_conv(k, s):
    from vanderer_jax.nets.efficientnet import DepthwiseConv
    x = jax.random.normal(jax.random.key(0), (2, 17, 16, 8))
    m = DepthwiseConv(k, s)
    p = m.init(jax.random.key(1), x)
    ref = nn.Conv(8, (k, k), strides=(s, s), padding=k // 2, feature_group_count=8, use_bias=False)
    np.testing.assert_allclose(m.apply(p, x), ref.apply(p, x), atol=1e-5)
