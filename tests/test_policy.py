"""The diffusion policy's pure functions (tiny preset)."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vanderer_jax.nets.layers import jit_fast_compile

from vanderer_jax import policy
from vanderer_jax.config import get_preset

TINY = get_preset("tiny")
CFG = TINY.policy
LS = TINY.vae.latent_shape


@pytest.fixture(scope="module")
def params():
    return policy.init_policy(jax.random.key(0), CFG, LS)


def test_normalisation_roundtrip_and_range():
    rng = np.random.default_rng(0)
    deltas = rng.uniform(-10, 20, size=(5, CFG.horizon, 2)).astype(np.float32)
    a = policy.normalize_deltas(deltas, CFG)
    np.testing.assert_allclose(policy.unnormalize_deltas(a, CFG), deltas, rtol=1e-5, atol=1e-4)
    lo = np.asarray(CFG.action_min) * CFG.waypoint_spacing
    hi = np.asarray(CFG.action_max) * CFG.waypoint_spacing
    np.testing.assert_allclose(policy.normalize_deltas(np.stack([lo, hi])[None], CFG), [[[-1, -1], [1, 1]]], atol=1e-6)
    # numpy re-derivation of NoMaD's normalisation
    ref = 2 * ((deltas / CFG.waypoint_spacing) - CFG.action_min) / (np.subtract(CFG.action_max, CFG.action_min)) - 1
    np.testing.assert_allclose(a, ref, rtol=1e-5, atol=1e-5)


def test_deltas_waypoints_roundtrip():
    rng = np.random.default_rng(1)
    deltas = rng.normal(size=(3, CFG.horizon, 2)).astype(np.float32)
    wp = policy.deltas_to_waypoints(deltas)
    np.testing.assert_allclose(wp, np.cumsum(deltas, axis=1), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(policy.waypoints_to_deltas(wp), deltas, rtol=1e-5, atol=1e-5)
    a = rng.uniform(-1, 1, size=(CFG.horizon, 2)).astype(np.float32)
    np.testing.assert_allclose(policy.waypoints_to_actions(policy.actions_to_waypoints(a, CFG), CFG), a,
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("sampler", ["ddim", "ddpm"])
def test_sample_actions_deterministic_vmappable_and_crn(params, sampler):
    cfg = dataclasses.replace(CFG, sampler=sampler)
    lat = jax.random.normal(jax.random.key(1), (2, CFG.context_frames) + LS)
    noise = jax.random.normal(jax.random.key(2), (2, 3, CFG.horizon, 2))
    keys = jax.random.split(jax.random.key(3), 2)
    f = jit_fast_compile(lambda p, l, n, k: policy.sample_actions(p, cfg, l, n, k))
    w0 = f(params, lat[0], noise[0], keys[0])
    assert w0.shape == (3, CFG.horizon, 2) and bool(jnp.all(jnp.isfinite(w0)))
    np.testing.assert_array_equal(f(params, lat[0], noise[0], keys[0]), w0)
    # vmapped over environments == one at a time (to float re-association, < 1 mm)
    wv = jit_fast_compile(jax.vmap(lambda l, n, k: policy.sample_actions(params, cfg, l, n, k)))(lat, noise, keys)
    np.testing.assert_allclose(wv[0], w0, rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(wv[1], f(params, lat[1], noise[1], keys[1]), rtol=1e-4, atol=1e-3)
    # the sample lies in the normalised box (x0 clipped) -> bounded per-step deltas
    d = policy.waypoints_to_deltas(w0)
    lo = np.asarray(CFG.action_min) * CFG.waypoint_spacing - 1e-4
    hi = np.asarray(CFG.action_max) * CFG.waypoint_spacing + 1e-4
    assert bool(jnp.all((d >= lo) & (d <= hi)))


def test_denoise_actions_common_random_numbers(params):
    """DDPM: each candidate's action depends only on its own initial noise and chain noise."""
    cfg = dataclasses.replace(CFG, sampler="ddpm")
    lat = jax.random.normal(jax.random.key(4), (CFG.context_frames,) + LS)
    c_t = policy.encode_context(params, cfg, lat)
    x_T = jax.random.normal(jax.random.key(5), (3, CFG.horizon, 2))
    chain = jax.random.normal(jax.random.key(6), (CFG.num_diffusion_steps, 3, CFG.horizon, 2))
    f = jit_fast_compile(lambda c, x, z: policy.denoise_actions(params, cfg, c, x, z))
    a = f(c_t, x_T, chain)
    b = f(c_t, x_T[::-1], chain[:, ::-1])
    np.testing.assert_allclose(a, b[::-1], rtol=1e-5, atol=1e-6)
    assert bool(jnp.all(jnp.abs(a) <= 1.0))
    with pytest.raises(ValueError, match="chain_noise"):
        policy.denoise_actions(params, cfg, c_t, x_T, chain[:, :2])
    with pytest.raises(ValueError, match="chain_noise"):
        policy.denoise_actions(params, cfg, c_t, x_T, None)
    with pytest.raises(ValueError, match="latents"):
        policy.encode_context(params, CFG, lat[:3])


def test_ddim_sampler_is_a_function_of_the_initial_noise_alone(params):
    """The default sampler: the chain noise has no effect, x_T decides the actions, and the
    result equals an independent numpy DDIM loop over the same eps-model (x0 clipped)."""
    from vanderer_jax import ddpm
    from vanderer_jax.nets.unet1d import unet_from_config

    assert CFG.sampler == "ddim"
    lat = jax.random.normal(jax.random.key(4), (CFG.context_frames,) + LS)
    c_t = policy.encode_context(params, CFG, lat)
    x_T = jax.random.normal(jax.random.key(5), (3, CFG.horizon, 2))
    chain = jax.random.normal(jax.random.key(6), (CFG.num_diffusion_steps, 3, CFG.horizon, 2))
    f = jit_fast_compile(lambda c, x, z: policy.denoise_actions(params, CFG, c, x, z))
    a = f(c_t, x_T, chain)
    np.testing.assert_array_equal(f(c_t, x_T, 3.0 * chain), a)
    np.testing.assert_array_equal(jit_fast_compile(lambda c, x: policy.denoise_actions(params, CFG, c, x))(c_t, x_T), a)
    assert float(jnp.max(jnp.abs(f(c_t, -x_T, chain) - a))) > 1e-3  # x_T does matter
    # numpy re-derivation: x0 = clip((x - sqrt(1 - ab) eps) / sqrt(ab)), x <- sqrt(ab') x0 + sqrt(1 - ab') eps
    sched = ddpm.make_schedule(CFG.num_diffusion_steps, CFG.beta_schedule)
    ab = np.asarray(sched.alphas_cumprod, np.float64)
    unet = unet_from_config(CFG)
    x = np.asarray(x_T, np.float64)
    for t in range(CFG.num_diffusion_steps - 1, -1, -1):
        eps = np.asarray(unet.apply(params.unet, jnp.asarray(x, jnp.float32), jnp.full((3,), t, jnp.int32),
                                    jnp.broadcast_to(c_t, (3, c_t.shape[0]))), np.float64)
        x0 = np.clip((x - np.sqrt(1 - ab[t]) * eps) / np.sqrt(ab[t]), -1, 1)
        a_prev = ab[t - 1] if t > 0 else 1.0
        x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * eps
    np.testing.assert_allclose(a, x, rtol=1e-4, atol=1e-4)
    # respaced: fewer steps, still deterministic and in the box
    few = dataclasses.replace(CFG, sampler_steps=2)
    b = jit_fast_compile(lambda c, x: policy.denoise_actions(params, few, c, x))(c_t, x_T)
    assert bool(jnp.all(jnp.abs(b) <= 1.0)) and not np.allclose(a, b)


def test_sampler_config_errors():
    with pytest.raises(ValueError, match="sampler must be one of"):
        dataclasses.replace(CFG, sampler="euler")
    for bad in (0, CFG.num_diffusion_steps + 1, 2.5, True):
        with pytest.raises(ValueError, match="sampler_steps"):
            dataclasses.replace(CFG, sampler_steps=bad)
    with pytest.raises(ValueError, match="ddpm"):
        dataclasses.replace(CFG, sampler="ddpm", sampler_steps=3)
    with pytest.raises(ValueError, match="sampler must be one of"):
        dataclasses.replace(TINY.nomad, sampler="DDIM")
    assert TINY.nomad.sampler == "ddpm"  # the NoMaD baseline keeps its literal sampler


def test_policy_loss_decreases(params):
    b = 4
    lat = jax.random.normal(jax.random.key(7), (b, CFG.context_frames) + LS)
    acts = jnp.tanh(jax.random.normal(jax.random.key(8), (b, CFG.horizon, 2)))
    opt = optax.adam(3e-3)
    key = jax.random.key(9)  # a fixed key: the same t and noise every step -> a fixed objective

    @jit_fast_compile
    def step(p, s):
        (loss, _), g = jax.value_and_grad(policy.policy_loss, has_aux=True)(p, CFG, lat, acts, key)
        u, s = opt.update(g, s, p)
        return optax.apply_updates(p, u), s, loss

    p, s = params, opt.init(params)
    losses = []
    for _ in range(20):
        p, s, loss = step(p, s)
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert losses[-1] < 0.5 * losses[0], losses


@pytest.fixture(scope="module")
def nomad_setup():
    cfg = TINY.nomad
    params = policy.init_nomad(jax.random.key(0), cfg)
    s = cfg.image_size
    frames = jax.random.randint(jax.random.key(1), (2, cfg.context_frames, s, s, 3), 0, 256).astype(jnp.uint8)
    return cfg, params, frames


def test_nomad_loss(nomad_setup):
    cfg, params, frames = nomad_setup
    acts = jnp.tanh(jax.random.normal(jax.random.key(2), (2, cfg.horizon, 2)))
    loss, _ = jit_fast_compile(lambda p, fr, a, k: policy.nomad_loss(p, cfg, fr, a, k))(
        params, frames, acts, jax.random.key(3))
    assert np.isfinite(float(loss))


def test_nomad_sample(nomad_setup):
    cfg, params, frames = nomad_setup
    noise = jax.random.normal(jax.random.key(4), (cfg.num_samples, cfg.horizon, 2))
    wp = jit_fast_compile(lambda p, fr, n, k: policy.sample_actions_nomad(p, cfg, fr, n, k))(
        params, frames[0], noise, jax.random.key(5))
    assert wp.shape == (cfg.num_samples, cfg.horizon, 2) and bool(jnp.all(jnp.isfinite(wp)))
    with pytest.raises(ValueError, match="frames"):
        policy.encode_context_nomad(params, cfg, frames[0, :3])
