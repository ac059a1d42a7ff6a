"""Context transformer of our diffusion policy: patch tokens of the context latents -> c_t.

Each latent (h, w, c) is cut into (h/p)(w/p) patches of p*p*c values (p = patch_size), linearly
embedded to `width`, plus a learned spatial position embedding (shared by the frames) and a
learned temporal (frame) embedding. `depth` pre-norm transformer blocks (GELU, ff = mlp_ratio *
width) over all F * (h/p)(w/p) tokens, a final LayerNorm, and a mean pool give c_t (width).
"""

from __future__ import annotations

import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.layers import PreNormBlock, patchify


class ContextTransformer(nn.Module):
    frames: int
    patch_size: int
    width: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0

    @nn.compact
    def __call__(self, latents):
        """latents (..., F, h, w, c) -> c_t (..., width)."""
        f, h, w, _ = latents.shape[-4:]
        if f != self.frames:
            raise ValueError(f"ContextTransformer expects {self.frames} frames, got {f}")
        tokens = patchify(latents, self.patch_size)  # (..., F, L, p*p*c)
        n = tokens.shape[-2]
        x = nn.Dense(self.width, name="patch_embed")(tokens)
        init = nn.initializers.normal(0.02)
        spatial = self.param("spatial_pos", init, (n, self.width))
        temporal = self.param("temporal_pos", init, (self.frames, self.width))
        x = x + spatial + temporal[:, None, :]
        x = x.reshape(*x.shape[:-3], f * n, self.width)
        ff = int(round(self.mlp_ratio * self.width))
        for i in range(self.depth):
            x = PreNormBlock(self.width, self.heads, ff, name=f"block{i}")(x)
        x = nn.LayerNorm(1e-5, name="ln_out")(x)
        return jnp.mean(x, axis=-2)


def context_transformer_from_config(cfg) -> ContextTransformer:
    return ContextTransformer(frames=cfg.context_frames, patch_size=cfg.patch_size, width=cfg.width,
                              depth=cfg.depth, heads=cfg.heads, mlp_ratio=getattr(cfg, "mlp_ratio", 4.0))
