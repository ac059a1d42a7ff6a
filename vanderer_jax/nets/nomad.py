"""NoMaD's vision encoder (exploration mode: goal masked, so no goal token).

Each of the F context frames -> EfficientNet encoder (pooled, Linear encoding_size) -> one token;
+ fixed sinusoidal position encoding; `depth` pre-norm transformer layers (`heads` heads, GELU,
ff_dim), no final norm (torch TransformerEncoder with norm_first and no `norm`); mean over the
frame tokens -> the observation encoding (encoding_size), the UNet's global condition.
"""

from __future__ import annotations

import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.efficientnet import EfficientNetEncoder
from vanderer_jax.nets.layers import PreNormBlock, sincos_1d

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class NoMaDVisionEncoder(nn.Module):
    frames: int
    width_mult: float
    depth_mult: float
    encoding_size: int
    depth: int
    heads: int
    ff_dim: int

    @nn.compact
    def __call__(self, images):
        """images (..., F, S, S, 3) float in [0, 1] -> encoding (..., encoding_size)."""
        if images.shape[-4] != self.frames:
            raise ValueError(f"NoMaDVisionEncoder expects {self.frames} frames, got {images.shape[-4]}")
        x = (images - jnp.asarray(IMAGENET_MEAN)) / jnp.asarray(IMAGENET_STD)
        tok = EfficientNetEncoder(self.width_mult, self.depth_mult, self.encoding_size, name="obs_encoder")(x)
        tok = tok + sincos_1d(self.frames, self.encoding_size)
        for i in range(self.depth):
            tok = PreNormBlock(self.encoding_size, self.heads, self.ff_dim, name=f"layer{i}")(tok)
        return jnp.mean(tok, axis=-2)


def nomad_encoder_from_config(cfg) -> NoMaDVisionEncoder:
    return NoMaDVisionEncoder(frames=cfg.context_frames, width_mult=cfg.width_mult, depth_mult=cfg.depth_mult,
                              encoding_size=cfg.encoding_size, depth=cfg.depth, heads=cfg.heads,
                              ff_dim=cfg.ff_dim)
