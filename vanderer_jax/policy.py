"""The diffusion policy (ours and the NoMaD baseline) as pure functions over parameter pytrees.

Ours: context latents (F, h, w, c) -> ContextTransformer -> c_t (width) -> ConditionalUnet1D
denoises N action sequences (N, H, 2) from their initial noises, with the configured sampler
(`cfg.sampler`: deterministic DDIM by default, or the literal K-step DDPM chain; one `lax.scan`).
NoMaD: frames (F, S, S, 3) uint8 -> EfficientNet tokens -> transformer -> mean -> c_t
(encoding_size) -> the same UNet and DDPM.

Actions are NoMaD's: per-step position deltas (dx forward, dy left, robot frame at the time of
the policy call) divided by `waypoint_spacing`, min/max-normalised to [-1, 1] with
`action_min` / `action_max`; waypoints are the cumulative sum of the unnormalised deltas (metres).

Every function is pure; `cfg` (PolicyConfig or NoMaDConfig) is static; randomness only through
the keys or noise arrays given. Shapes are checked at the boundary (trace time) with messages
saying what was expected. All losses return (loss, aux dict) for `value_and_grad(has_aux=True)`.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from vanderer_jax import ddpm
from vanderer_jax.config import NoMaDConfig, PolicyConfig
from vanderer_jax.nets.context_transformer import context_transformer_from_config
from vanderer_jax.nets.layers import jit_fast_compile
from vanderer_jax.nets.nomad import nomad_encoder_from_config
from vanderer_jax.nets.unet1d import unet_from_config


class PolicyParams(NamedTuple):
    context: Any  # ContextTransformer variables
    unet: Any  # ConditionalUnet1D variables


class NoMaDParams(NamedTuple):
    vision: Any  # NoMaDVisionEncoder variables (EfficientNet + transformer)
    unet: Any  # ConditionalUnet1D variables


def _cond_dim(cfg) -> int:
    return cfg.width if isinstance(cfg, PolicyConfig) else cfg.encoding_size


def _check_latent_shape(cfg: PolicyConfig, latent_shape) -> tuple[int, int, int]:
    latent_shape = tuple(int(s) for s in latent_shape)
    if len(latent_shape) != 3:
        raise ValueError(f"latent_shape must be (h, w, c), got {latent_shape}")
    h, w, _ = latent_shape
    if h % cfg.patch_size or w % cfg.patch_size:
        raise ValueError(f"latent (h, w) = ({h}, {w}) must divide by PolicyConfig.patch_size={cfg.patch_size}")
    return latent_shape


# --------------------------------------------------------------------------------------------
# init


def init_policy(key, cfg: PolicyConfig, latent_shape) -> PolicyParams:
    """Fresh parameters of our DP for context latents of shape (context_frames, *latent_shape)."""
    latent_shape = _check_latent_shape(cfg, latent_shape)

    def init(key):
        k1, k2 = jax.random.split(key)
        ctx = context_transformer_from_config(cfg).init(
            k1, jnp.zeros((1, cfg.context_frames) + latent_shape, jnp.float32))
        unet = unet_from_config(cfg).init(
            k2, jnp.zeros((1, cfg.horizon, 2), jnp.float32), jnp.zeros((1,), jnp.int32),
            jnp.zeros((1, cfg.width), jnp.float32))
        return PolicyParams(ctx, unet)

    return jit_fast_compile(init)(key)  # one cheap compile beats op-by-op initialisation


def init_nomad(key, cfg: NoMaDConfig) -> NoMaDParams:
    """Fresh parameters of the NoMaD baseline for (context_frames, image_size, image_size, 3) frames."""
    s = cfg.image_size

    def init(key):
        k1, k2 = jax.random.split(key)
        vision = nomad_encoder_from_config(cfg).init(k1, jnp.zeros((1, cfg.context_frames, s, s, 3), jnp.float32))
        unet = unet_from_config(cfg).init(
            k2, jnp.zeros((1, cfg.horizon, 2), jnp.float32), jnp.zeros((1,), jnp.int32),
            jnp.zeros((1, cfg.encoding_size), jnp.float32))
        return NoMaDParams(vision, unet)

    return jit_fast_compile(init)(key)


# --------------------------------------------------------------------------------------------
# action representation


def _range(cfg):
    lo = jnp.asarray(cfg.action_min, jnp.float32)
    hi = jnp.asarray(cfg.action_max, jnp.float32)
    return lo, hi


def normalize_deltas(deltas, cfg):
    """Per-step deltas (..., H, 2) in metres -> normalised actions in [-1, 1] (NoMaD's)."""
    lo, hi = _range(cfg)
    x = jnp.asarray(deltas, jnp.float32) / cfg.waypoint_spacing
    return 2.0 * (x - lo) / (hi - lo) - 1.0


def unnormalize_deltas(actions, cfg):
    """Normalised actions (..., H, 2) -> per-step deltas in metres (inverse of `normalize_deltas`)."""
    lo, hi = _range(cfg)
    x = (jnp.asarray(actions, jnp.float32) + 1.0) * 0.5 * (hi - lo) + lo
    return x * cfg.waypoint_spacing


def deltas_to_waypoints(deltas, cfg=None):
    """Per-step deltas (..., H, 2) metres -> waypoints (..., H, 2): cumulative sum over H.

    Robot frame of the policy call: x forward, y left. `cfg` is accepted for symmetry, unused.
    """
    return jnp.cumsum(jnp.asarray(deltas, jnp.float32), axis=-2)


def waypoints_to_deltas(waypoints, cfg=None):
    """Waypoints (..., H, 2) -> per-step deltas (..., H, 2), the first from the origin."""
    w = jnp.asarray(waypoints, jnp.float32)
    return jnp.diff(w, axis=-2, prepend=jnp.zeros_like(w[..., :1, :]))


def actions_to_waypoints(actions, cfg):
    """Normalised actions (..., H, 2) -> waypoints in metres (NoMaD's `get_action`)."""
    return deltas_to_waypoints(unnormalize_deltas(actions, cfg))


def waypoints_to_actions(waypoints, cfg):
    """Waypoints in metres (..., H, 2) -> normalised actions (the training targets)."""
    return normalize_deltas(waypoints_to_deltas(waypoints), cfg)


# --------------------------------------------------------------------------------------------
# context encoders


def _check_latents(cfg: PolicyConfig, latents, batched: bool):
    f = cfg.context_frames
    nd = 5 if batched else 4
    shape = tuple(latents.shape)
    if len(shape) != nd or shape[-4] != f or shape[-3] % cfg.patch_size or shape[-2] % cfg.patch_size:
        want = "(B, " if batched else "("
        raise ValueError(f"latents must have shape {want}{f}, h, w, c) with h, w divisible by "
                         f"patch_size={cfg.patch_size} (context frames, oldest first), got {shape}")


def encode_context(params: PolicyParams, cfg: PolicyConfig, latents):
    """Context latents (F, h, w, c) -> c_t (width,). A leading batch axis (B, F, h, w, c) -> (B, width)
    is accepted too."""
    _check_latents(cfg, latents, batched=latents.ndim == 5)
    return context_transformer_from_config(cfg).apply(params.context, jnp.asarray(latents, jnp.float32))


def _check_frames(cfg: NoMaDConfig, frames, batched: bool):
    s, f = cfg.image_size, cfg.context_frames
    nd = 5 if batched else 4
    if frames.ndim != nd or tuple(frames.shape[-4:]) != (f, s, s, 3):
        want = "(B, " if batched else "("
        raise ValueError(f"frames must have shape {want}{f}, {s}, {s}, 3) uint8 (context frames, oldest "
                         f"first), got {tuple(frames.shape)}")


def _frames_to_float(frames):
    frames = jnp.asarray(frames)
    if frames.dtype == jnp.uint8:
        return frames.astype(jnp.float32) / 255.0
    return frames.astype(jnp.float32)


def encode_context_nomad(params: NoMaDParams, cfg: NoMaDConfig, frames):
    """NoMaD: frames (F, S, S, 3) uint8 (or float in [0, 1]) -> encoding (encoding_size,).
    A leading batch axis is accepted too."""
    _check_frames(cfg, frames, batched=frames.ndim == 5)
    return nomad_encoder_from_config(cfg).apply(params.vision, _frames_to_float(frames))


# --------------------------------------------------------------------------------------------
# sampling


def _schedule(cfg):
    return ddpm.make_schedule(cfg.num_diffusion_steps, cfg.beta_schedule)


def sampler_steps(cfg) -> int:
    """Reverse steps the configured sampler takes (DDPM: all K; DDIM: `sampler_steps` or K)."""
    return cfg.sampler_steps or cfg.num_diffusion_steps


def _denoise(unet_params, cfg, c_t, x_T, chain_noise):
    n, horizon, dim = x_T.shape
    if (horizon, dim) != (cfg.horizon, 2) or x_T.ndim != 3:
        raise ValueError(f"x_T must have shape (N, {cfg.horizon}, 2), got {tuple(x_T.shape)}")
    k = cfg.num_diffusion_steps
    if cfg.sampler == "ddpm":
        if chain_noise is None or tuple(chain_noise.shape) != (k, n, cfg.horizon, 2):
            got = None if chain_noise is None else tuple(chain_noise.shape)
            raise ValueError(f"the 'ddpm' sampler needs chain_noise of shape (K={k}, N={n}, {cfg.horizon}, 2), "
                             f"got {got}")
    cd = _cond_dim(cfg)
    if tuple(c_t.shape) != (cd,):
        raise ValueError(f"c_t must have shape ({cd},), got {tuple(c_t.shape)}")
    unet = unet_from_config(cfg)
    cond = jnp.broadcast_to(c_t, (n, cd))

    def eps_fn(x, t):
        return unet.apply(unet_params, x, jnp.broadcast_to(t, (n,)), cond)

    if cfg.sampler == "ddim":
        # deterministic: x_T alone decides the actions (x0 clipped to [-1, 1] as in training's
        # range; the model's own eps drives the direction term, diffusers' default)
        return ddpm.ddim_sample(_schedule(cfg), eps_fn, x_T.astype(jnp.float32), sampler_steps(cfg),
                                clip_sample=True)
    return ddpm.sample(_schedule(cfg), eps_fn, x_T.astype(jnp.float32),
                       noises=chain_noise.astype(jnp.float32), clip_sample=True)


def denoise_actions(params: PolicyParams, cfg: PolicyConfig, c_t, x_T, chain_noise=None):
    """N action sequences sharing c_t from initial noises x_T (N, H, 2) -> normalised actions (N, H, 2).

    `cfg.sampler == "ddim"` (default): deterministic DDIM, `chain_noise` unused (may be None), so
    the map x_T -> actions is a function of x_T alone. `"ddpm"`: the literal K-step DDPM chain with
    the per-step noises `chain_noise` (K, N, H, 2) (row i is the i-th reverse step's noise).
    Deterministic given its inputs; differentiable w.r.t. x_T.
    """
    return _denoise(params.unet, cfg, c_t, x_T, chain_noise)


def denoise_actions_nomad(params: NoMaDParams, cfg: NoMaDConfig, c_t, x_T, chain_noise=None):
    """As `denoise_actions`, for the NoMaD baseline (c_t = `encode_context_nomad`)."""
    return _denoise(params.unet, cfg, c_t, x_T, chain_noise)


def sample_actions(params: PolicyParams, cfg: PolicyConfig, latents, noise, key):
    """Context latents (F, h, w, c), initial noise (N, H, 2), key -> waypoints (N, H, 2) metres.

    `key` draws the K per-step chain noises (used by the "ddpm" sampler only). Pure and vmappable.
    """
    c_t = encode_context(params, cfg, latents)
    chain = ddpm.draw_chain_noise(key, cfg.num_diffusion_steps, noise.shape)
    return actions_to_waypoints(denoise_actions(params, cfg, c_t, noise, chain), cfg)


def sample_actions_nomad(params: NoMaDParams, cfg: NoMaDConfig, frames, noise, key):
    """NoMaD: frames (F, S, S, 3) uint8, noise (N, H, 2), key -> waypoints (N, H, 2) metres."""
    c_t = encode_context_nomad(params, cfg, frames)
    chain = ddpm.draw_chain_noise(key, cfg.num_diffusion_steps, noise.shape)
    return actions_to_waypoints(denoise_actions_nomad(params, cfg, c_t, noise, chain), cfg)


# --------------------------------------------------------------------------------------------
# training losses


def denoiser_loss(unet_params, cfg, cond, actions, key):
    """The DDPM epsilon MSE of the denoiser alone, given encoded contexts cond (B, D) and
    normalised actions (B, H, 2): what the policies train, and what a fine-tune with a frozen
    context encoder trains on precomputed encodings."""
    b = actions.shape[0]
    if tuple(actions.shape) != (b, cfg.horizon, 2):
        raise ValueError(f"actions must have shape (B, {cfg.horizon}, 2) normalised, got {tuple(actions.shape)}")
    if cond.shape[0] != b:
        raise ValueError(f"batch sizes differ: context batch {cond.shape[0]}, actions batch {b}")
    k_t, k_n = jax.random.split(key)
    sched = _schedule(cfg)
    t = jax.random.randint(k_t, (b,), 0, cfg.num_diffusion_steps, dtype=jnp.int32)
    noise = jax.random.normal(k_n, actions.shape, jnp.float32)
    noisy = ddpm.add_noise(sched, actions.astype(jnp.float32), noise, t)
    pred = unet_from_config(cfg).apply(unet_params, noisy, t, cond)
    loss = jnp.mean((pred - noise) ** 2)
    return loss, {"loss": loss}


def policy_loss(params: PolicyParams, cfg: PolicyConfig, latents_batch, actions_batch, key):
    """DDPM epsilon-prediction MSE: latents (B, F, h, w, c), normalised actions (B, H, 2) -> (loss, aux)."""
    _check_latents(cfg, latents_batch, batched=True)
    c_t = encode_context(params, cfg, latents_batch)
    return denoiser_loss(params.unet, cfg, c_t, actions_batch, key)


def nomad_loss(params: NoMaDParams, cfg: NoMaDConfig, frames_batch, actions_batch, key):
    """NoMaD's DDPM epsilon MSE on frames (B, F, S, S, 3) uint8 and normalised actions (B, H, 2)."""
    _check_frames(cfg, frames_batch, batched=True)
    c_t = encode_context_nomad(params, cfg, frames_batch)
    return denoiser_loss(params.unet, cfg, c_t, actions_batch, key)
