"""Small convolutional VAE: (S, S, 3) images <-> (S/8, S/8, latent_channels) latents.

Encoder: conv_in -> for each of the 3 stages [ResBlock(ch_i), stride-2 conv] -> mid ResBlock ->
GroupNorm, SiLU, conv -> (mean, logvar). Decoder mirrors it with nearest-neighbour 2x upsampling +
conv. ResBlock = (GroupNorm, SiLU, conv3x3) x 2 + 1x1 shortcut when channels change.
Images enter as [-1, 1]; the decoder predicts [-1, 1] (unbounded, linear head).

Public API (pure functions; `cfg` is a static VAEConfig):
  init_vae(key, cfg) -> params
  vae_encode(params, cfg, images) -> latents * cfg.scale_factor   (the posterior mean)
  vae_decode(params, cfg, latents) -> images in [0, 1] (float32)
  vae_loss(params, cfg, images, key) -> (loss, aux)
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.config import VAEConfig
from vanderer_jax.nets.layers import group_norm, jit_fast_compile


class ResBlock2D(nn.Module):
    features: int
    groups: int

    @nn.compact
    def __call__(self, x):
        h = nn.silu(group_norm(x.shape[-1], self.groups, 2, name="norm0")(x))
        h = nn.Conv(self.features, (3, 3), padding=1, name="conv0")(h)
        h = nn.silu(group_norm(self.features, self.groups, 2, name="norm1")(h))
        h = nn.Conv(self.features, (3, 3), padding=1, name="conv1")(h)
        if x.shape[-1] != self.features:
            x = nn.Conv(self.features, (1, 1), name="shortcut")(x)
        return x + h


class Encoder(nn.Module):
    channels: tuple[int, ...]
    latent_channels: int
    groups: int

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.channels[0], (3, 3), padding=1, name="conv_in")(x)
        for i, ch in enumerate(self.channels):
            x = ResBlock2D(ch, self.groups, name=f"res{i}")(x)
            x = nn.Conv(ch, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)), name=f"down{i}")(x)
        x = ResBlock2D(self.channels[-1], self.groups, name="mid")(x)
        x = nn.silu(group_norm(self.channels[-1], self.groups, 2, name="norm_out")(x))
        moments = nn.Conv(2 * self.latent_channels, (3, 3), padding=1, name="conv_out")(x)
        mean, logvar = jnp.split(moments, 2, axis=-1)
        return mean, jnp.clip(logvar, -30.0, 20.0)


class Decoder(nn.Module):
    channels: tuple[int, ...]
    groups: int

    @nn.compact
    def __call__(self, z):
        x = nn.Conv(self.channels[-1], (3, 3), padding=1, name="conv_in")(z)
        x = ResBlock2D(self.channels[-1], self.groups, name="mid")(x)
        for i in reversed(range(len(self.channels))):
            ch = self.channels[i]
            x = jnp.repeat(jnp.repeat(x, 2, axis=-3), 2, axis=-2)  # nearest 2x
            x = nn.Conv(ch, (3, 3), padding=1, name=f"up{i}")(x)
            x = ResBlock2D(ch, self.groups, name=f"res{i}")(x)
        x = nn.silu(group_norm(self.channels[0], self.groups, 2, name="norm_out")(x))
        return nn.Conv(3, (3, 3), padding=1, name="conv_out")(x)


class VAE(nn.Module):
    channels: tuple[int, ...]
    latent_channels: int
    groups: int

    def setup(self):
        self.encoder = Encoder(self.channels, self.latent_channels, self.groups)
        self.decoder = Decoder(self.channels, self.groups)

    def encode(self, x):
        return self.encoder(x)

    def decode(self, z):
        return self.decoder(z)

    def __call__(self, x):
        mean, _ = self.encoder(x)
        return self.decoder(mean)


def _module(cfg: VAEConfig) -> VAE:
    return VAE(tuple(cfg.channels), cfg.latent_channels, getattr(cfg, "norm_groups", 8))


def _check_images(cfg: VAEConfig, images, what="images"):
    s = cfg.image_size
    if images.ndim < 3 or tuple(images.shape[-3:]) != (s, s, 3):
        raise ValueError(f"{what} must have shape (..., {s}, {s}, 3) for VAEConfig.image_size={s}, "
                         f"got {tuple(images.shape)}")


def _to_unit_range(images):
    """uint8 [0, 255] -> [-1, 1]; floats are taken as [0, 1]."""
    if images.dtype == jnp.uint8:
        x = images.astype(jnp.float32) / 255.0
    else:
        x = images.astype(jnp.float32)
    return 2.0 * x - 1.0


def init_vae(key, cfg: VAEConfig):
    """Fresh VAE parameters for `cfg`."""
    s = cfg.image_size
    return jit_fast_compile(lambda k: _module(cfg).init(k, jnp.zeros((1, s, s, 3), jnp.float32)))(key)


def _flat_apply(fn, x, inner_ndim: int):
    lead = x.shape[: x.ndim - inner_ndim]
    y = fn(x.reshape((-1,) + x.shape[x.ndim - inner_ndim:]))
    return jax.tree_util.tree_map(lambda a: a.reshape(lead + a.shape[1:]), y)


def vae_encode(params, cfg: VAEConfig, images):
    """images (..., S, S, 3) uint8 (or float in [0, 1]) -> latents (..., S/8, S/8, c) * scale_factor.

    Deterministic: the posterior mean. Any leading axes are kept.
    """
    _check_images(cfg, images)
    x = _to_unit_range(jnp.asarray(images))
    mean, _ = _flat_apply(lambda a: _module(cfg).apply(params, a, method=VAE.encode), x, 3)
    return mean * cfg.scale_factor


def vae_decode(params, cfg: VAEConfig, latents):
    """latents (..., S/8, S/8, c) (scaled, as vae_encode returns) -> float32 images in [0, 1]."""
    if latents.ndim < 3 or tuple(latents.shape[-3:]) != tuple(cfg.latent_shape):
        raise ValueError(f"latents must have shape (..., {', '.join(map(str, cfg.latent_shape))}), "
                         f"got {tuple(latents.shape)}")
    z = jnp.asarray(latents, jnp.float32) / cfg.scale_factor
    out = _flat_apply(lambda a: _module(cfg).apply(params, a, method=VAE.decode), z, 3)
    return jnp.clip((out + 1.0) * 0.5, 0.0, 1.0)


def vae_loss(params, cfg: VAEConfig, images, key):
    """Reparameterised VAE loss on a batch (B, S, S, 3) (uint8 or float [0, 1]).

    As in latent-diffusion: per-sample summed reconstruction error (cfg.recon_loss: "mse", "l1" or
    "mse+l1") plus cfg.kl_weight * per-sample summed KL(q(z|x) || N(0, I)), averaged over the batch,
    then divided by the number of pixel values so that the loss reads per pixel.
    Returns (loss, {"recon": per-pixel recon error, "kl": per-sample KL, "loss": loss}).
    """
    _check_images(cfg, images)
    if images.ndim != 4:
        raise ValueError(f"vae_loss expects a batch (B, S, S, 3), got {tuple(images.shape)}")
    x = _to_unit_range(jnp.asarray(images))
    module = _module(cfg)
    mean, logvar = module.apply(params, x, method=VAE.encode)
    z = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
    rec = module.apply(params, z, method=VAE.decode)
    err = rec - x
    kind = getattr(cfg, "recon_loss", "mse")
    if kind == "mse":
        per_px = err ** 2
    elif kind == "l1":
        per_px = jnp.abs(err)
    else:
        per_px = err ** 2 + jnp.abs(err)
    n_pix = math.prod(x.shape[1:])
    recon_sum = jnp.sum(per_px, axis=(1, 2, 3))
    kl = 0.5 * jnp.sum(mean ** 2 + jnp.exp(logvar) - 1.0 - logvar, axis=(1, 2, 3))
    loss = jnp.mean(recon_sum + cfg.kl_weight * kl) / n_pix
    return loss, {"recon": jnp.mean(recon_sum) / n_pix, "kl": jnp.mean(kl), "loss": loss}
