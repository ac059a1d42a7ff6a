"""Conditional Diffusion Transformer (NWM-style CDiT) over VAE latents.

Target: the noisy latent x_t (h, w, c), patchified (patch p) -> Linear(width) + learned position
embedding -> L = (h/p)(w/p) tokens. Context: F latents through the same patch embedding + the same
spatial position embedding, LayerNorm (no affine); each block projects them to cross-attention keys
and values and adds a learned per-frame (slot) vector to each. Conditioning vector
c = t_emb(t) + rel_time_emb(offset) + action_emb(dx, dy, dyaw), where the action embedding is three
separate sinusoidal embeddings + MLPs of widths width//3, width//3 and the rest, concatenated.

Block (adaLN-Zero, 9 modulation vectors from SiLU(c), zero-initialised):
  x += g1 * SelfAttn(mod(LN x, s1, b1))
  x += g2 * CrossAttn(q = mod(LN x, s2, b2), k/v = context)
  x += g3 * MLP_gelu_tanh(mod(LN x, s3, b3))
Final: adaLN (shift, scale; zero-init) + zero-init Linear to p*p*c, unpatchify. A fresh model
predicts exactly 0.

Deliberate difference from NWM: NWM also modulates the context tokens with c (which depends on the
diffusion step). Here the context tokens are not modulated, and the frame-slot embedding is added
after the per-token key/value projection (equivalent to adding it to the normalised tokens before a
linear projection). Hence the keys/values of each context frame depend only on that frame: they are
computed once per frame (`frame_kv`), assembled into a window (`window_kv`, cheap: adds the slot
vectors), and reused across all denoising steps, all candidates sharing the context, and, in an
autoregressive rollout, across the steps in which the frame stays in the window.

Mixed precision (`dtype`, e.g. bfloat16 for the GPU's tensor cores): parameters stay float32, every
Dense and attention matmul runs in `dtype`, the residual stream, LayerNorm statistics and the
softmax stay float32 (float32 + bfloat16 promotes to float32), and the output is cast back to the
input's dtype. `dtype=None` is plain float32.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.layers import attend, attend_parts, dit_timestep_embedding, gelu_tanh, patchify, unpatchify

_zeros = nn.initializers.zeros
_xavier = nn.initializers.xavier_uniform()


def _modulate(x, shift, scale):
    return x * (1.0 + scale[..., None, :]) + shift[..., None, :]


class TimestepEmbedder(nn.Module):
    """DiT's: sinusoidal(freq_dim) -> Linear(dim) -> SiLU -> Linear(dim)."""

    dim: int
    freq_dim: int = 256

    @nn.compact
    def __call__(self, t):
        e = dit_timestep_embedding(t, self.freq_dim)
        e = nn.Dense(self.dim, kernel_init=nn.initializers.normal(0.02), name="fc0")(e)
        return nn.Dense(self.dim, kernel_init=nn.initializers.normal(0.02), name="fc1")(nn.silu(e))


class CDiT(nn.Module):
    latent_shape: tuple[int, int, int]
    frames: int
    patch_size: int
    width: int
    depth: int
    heads: int
    mlp_ratio: float = 4.0
    freq_dim: int = 256
    dtype: Any = None  # matmul dtype (None: float32); see the module docstring

    def setup(self):
        h, w, c = self.latent_shape
        p = self.patch_size
        self.num_tokens = (h // p) * (w // p)
        W = self.width
        self.patch_embed = nn.Dense(W, kernel_init=_xavier, dtype=self.dtype, name="patch_embed")
        self.pos_embed = self.param("pos_embed", nn.initializers.normal(0.02), (self.num_tokens, W))
        self.t_embed = TimestepEmbedder(W, self.freq_dim, name="t_embed")
        self.rel_t_embed = TimestepEmbedder(W, self.freq_dim, name="rel_t_embed")
        d1 = W // 3
        self.act_x = TimestepEmbedder(d1, self.freq_dim, name="act_x")
        self.act_y = TimestepEmbedder(d1, self.freq_dim, name="act_y")
        self.act_yaw = TimestepEmbedder(W - 2 * d1, self.freq_dim, name="act_yaw")
        self.ctx_norm = nn.LayerNorm(1e-6, use_bias=False, use_scale=False, name="ctx_norm")
        # per block: context key/value projections and the slot vectors
        self.ctx_kv = [nn.Dense(2 * W, kernel_init=_xavier, dtype=self.dtype, name=f"block{i}_ctx_kv")
                       for i in range(self.depth)]
        self.slot_kv = self.param("slot_kv", nn.initializers.normal(0.02), (self.depth, 2, self.frames, W))
        self.blocks = [CDiTBlock(W, self.heads, self.mlp_ratio, dtype=self.dtype, name=f"block{i}")
                       for i in range(self.depth)]
        self.final_mod = nn.Dense(2 * W, kernel_init=_zeros, name="final_mod")
        self.final_norm = nn.LayerNorm(1e-6, use_bias=False, use_scale=False, name="final_norm")
        self.final_linear = nn.Dense(p * p * c, kernel_init=_zeros, dtype=self.dtype, name="final_linear")

    def _tokens(self, latents):
        return self.patch_embed(patchify(latents, self.patch_size)) + self.pos_embed

    def frame_kv(self, latents):
        """latents (..., h, w, c) -> per-frame context keys/values (..., depth, 2, L, width), no slot term."""
        tok = self.ctx_norm(self._tokens(latents))
        kv = jnp.stack([proj(tok) for proj in self.ctx_kv], axis=-3)  # (..., depth, L, 2W)
        k, v = jnp.split(kv, 2, axis=-1)
        return jnp.stack([k, v], axis=-3)  # (..., depth, 2, L, W)

    def window_kv(self, fkv):
        """Per-frame kv (..., F, depth, 2, L, W) -> window kv (..., depth, 2, F*L, W) with slot vectors."""
        return self._window(fkv, 0)

    def _window(self, fkv, first_slot: int):
        """Frames (..., f, depth, 2, L, W) at window positions first_slot.. -> (..., depth, 2, f*L, W)."""
        slot = jnp.moveaxis(self.slot_kv, 2, 0)[..., None, :]  # (F, depth, 2, 1, W)
        fkv = fkv + slot[first_slot:first_slot + fkv.shape[-5]]
        fkv = jnp.moveaxis(fkv, -5, -3)  # (..., depth, 2, f, L, W)
        # stored in the matmul dtype: it is only ever an attention operand
        return fkv.reshape(*fkv.shape[:-3], -1, fkv.shape[-1]).astype(self.dtype or fkv.dtype)

    def window_kv_parts(self, fkv_shared, fkv_own):
        """`window_kv` of a window whose first s frames (`fkv_shared` (s, depth, 2, L, W), e.g. real
        frames that every candidate shares) and last F - s frames (`fkv_own` (..., F-s, ...), e.g.
        each candidate's predictions) are kept apart: a tuple of window kvs (depth, 2, s*L, W) and
        (..., depth, 2, (F-s)*L, W), an empty part (None or 0 frames) left out. `denoise` takes the
        tuple; the attention is the same as over `window_kv` of the concatenated frames."""
        s = 0 if fkv_shared is None else fkv_shared.shape[-5]
        return tuple(self._window(fkv, first) for fkv, first in ((fkv_shared, 0), (fkv_own, s))
                     if fkv is not None and fkv.shape[-5] > 0)

    def encode_context(self, context):
        """context latents (..., F, h, w, c) -> window kv (..., depth, 2, F*L, W)."""
        return self.window_kv(self.frame_kv(context))

    def cond(self, t, action, offset):
        """t (...,), action (..., 3) normalised (dx, dy, dyaw), offset (...,) -> c (..., W)."""
        a = self.act_x(action[..., 0]), self.act_y(action[..., 1]), self.act_yaw(action[..., 2])
        return self.t_embed(t) + self.rel_t_embed(offset) + jnp.concatenate(a, axis=-1)

    def denoise(self, x_t, t, kv, action, offset):
        """x_t (..., h, w, c), t (...,), kv (..., depth, 2, F*L, W) or a tuple of parts
        (`window_kv_parts`), action (..., 3), offset (...,) -> eps."""
        h, w, c = self.latent_shape
        x = self._tokens(x_t)
        cvec = nn.silu(self.cond(t, action, offset))
        parts = kv if isinstance(kv, tuple) else (kv,)  # a tuple from `window_kv_parts`
        for i, blk in enumerate(self.blocks):
            x = blk(x, cvec, [p[..., i, 0, :, :] for p in parts], [p[..., i, 1, :, :] for p in parts])
        shift, scale = jnp.split(self.final_mod(cvec), 2, axis=-1)
        x = self.final_linear(_modulate(self.final_norm(x), shift, scale))
        return unpatchify(x, self.patch_size, h, w, c).astype(x_t.dtype)

    def __call__(self, x_t, t, context, action, offset):
        return self.denoise(x_t, t, self.encode_context(context), action, offset)


class CDiTBlock(nn.Module):
    width: int
    heads: int
    mlp_ratio: float
    dtype: Any = None

    @nn.compact
    def __call__(self, x, c_silu, k, v):
        W = self.width
        dense = lambda n, name, init=_xavier: nn.Dense(n, kernel_init=init, dtype=self.dtype, name=name)  # noqa: E731
        mods = dense(9 * W, "adaln", _zeros)(c_silu)
        sh1, sc1, g1, sh2, sc2, g2, sh3, sc3, g3 = jnp.split(mods, 9, axis=-1)
        ln = lambda name: nn.LayerNorm(1e-6, use_bias=False, use_scale=False, name=name)  # noqa: E731
        h = _modulate(ln("norm1")(x), sh1, sc1)
        q_, k_, v_ = jnp.split(dense(3 * W, "qkv")(h), 3, axis=-1)
        x = x + g1[..., None, :] * dense(W, "attn_out")(attend(q_, k_, v_, self.heads))
        h = _modulate(ln("norm2")(x), sh2, sc2)
        q = dense(W, "cross_q")(h)
        # k, v: lists of key/value sets (one, or the parts of `CDiT.window_kv_parts`)
        cross = attend(q, k[0], v[0], self.heads) if len(k) == 1 else attend_parts(q, list(zip(k, v)), self.heads)
        x = x + g2[..., None, :] * dense(W, "cross_out")(cross)
        h = _modulate(ln("norm3")(x), sh3, sc3)
        hid = int(round(self.mlp_ratio * W))
        h = dense(hid, "mlp0")(h)
        h = dense(W, "mlp1")(gelu_tanh(h))
        return x + g3[..., None, :] * h


def cdit_from_config(cfg, latent_shape) -> CDiT:
    return CDiT(latent_shape=tuple(int(s) for s in latent_shape), frames=cfg.context_frames,
                patch_size=cfg.patch_size, width=cfg.width, depth=cfg.depth, heads=cfg.heads,
                mlp_ratio=cfg.mlp_ratio, freq_dim=getattr(cfg, "frequency_embed_dim", 256),
                dtype=compute_dtype(cfg))


def compute_dtype(cfg):
    """The CDiT's matmul dtype from `WorldModelConfig.compute_dtype` (None for float32)."""
    name = getattr(cfg, "compute_dtype", "float32")
    return None if name == "float32" else jnp.dtype(name)
