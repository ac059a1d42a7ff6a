"""Small building blocks shared by the nets: embeddings, norms, attention, transformer blocks.

All modules take channels-last inputs with any number of leading (batch) axes.
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import flax.linen as nn


def mish(x):
    """Mish activation x * tanh(softplus(x)) (diffusion_policy's UNet nonlinearity)."""
    return x * jnp.tanh(jax.nn.softplus(x))


def gelu_exact(x):
    return jax.nn.gelu(x, approximate=False)


def gelu_tanh(x):
    return jax.nn.gelu(x, approximate=True)


def safe_groups(channels: int, groups: int) -> int:
    """The largest group count <= `groups` that divides `channels` (at least 1)."""
    g = max(1, min(groups, channels))
    while channels % g:
        g -= 1
    return g


def group_norm(channels: int, groups: int, spatial_dims: int, name: str | None = None) -> nn.GroupNorm:
    """GroupNorm over the trailing `spatial_dims` axes and channels, so any leading axes are batch.

    eps = 1e-5 as torch.nn.GroupNorm.
    """
    axes = tuple(range(-1 - spatial_dims, 0))
    return nn.GroupNorm(num_groups=safe_groups(channels, groups), epsilon=1e-5, reduction_axes=axes,
                        use_fast_variance=False, name=name)


def dp_sinusoidal_embedding(x, dim: int):
    """diffusion_policy's SinusoidalPosEmb: freqs exp(-log(1e4) i / (half - 1)), [sin, cos]."""
    half = dim // 2
    scale = math.log(10000.0) / max(half - 1, 1)
    freqs = jnp.exp(-scale * jnp.arange(half, dtype=jnp.float32))
    args = jnp.asarray(x, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(args), jnp.cos(args)], axis=-1)


def dit_timestep_embedding(x, dim: int, max_period: float = 10000.0):
    """DiT's timestep embedding: freqs exp(-log(max_period) i / half), [cos, sin] (zero pad if odd)."""
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half, dtype=jnp.float32) / half)
    args = jnp.asarray(x, jnp.float32)[..., None] * freqs
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    if dim % 2:
        emb = jnp.concatenate([emb, jnp.zeros_like(emb[..., :1])], axis=-1)
    return emb


def sincos_1d(length: int, dim: int):
    """Fixed 1-d sinusoidal position table (length, dim), as in `Attention is all you need`."""
    pos = jnp.arange(length, dtype=jnp.float32)[:, None]
    i = jnp.arange(0, dim, 2, dtype=jnp.float32)
    div = jnp.exp(-math.log(10000.0) * i / dim)
    table = jnp.zeros((length, dim), jnp.float32)
    table = table.at[:, 0::2].set(jnp.sin(pos * div))
    table = table.at[:, 1::2].set(jnp.cos(pos * div)[:, : dim // 2])
    return table


def patchify(x, p: int):
    """(..., h, w, c) -> (..., (h/p)(w/p), p*p*c), row-major over patches."""
    *lead, h, w, c = x.shape
    x = x.reshape(*lead, h // p, p, w // p, p, c)
    x = jnp.moveaxis(x, -4, -3)  # (..., h/p, w/p, p, p, c)
    return x.reshape(*lead, (h // p) * (w // p), p * p * c)


def unpatchify(x, p: int, h: int, w: int, c: int):
    """Inverse of `patchify`: (..., (h/p)(w/p), p*p*c) -> (..., h, w, c)."""
    lead = x.shape[:-2]
    x = x.reshape(*lead, h // p, w // p, p, p, c)
    x = jnp.moveaxis(x, -3, -4)  # (..., h/p, p, w/p, p, c)
    return x.reshape(*lead, h, w, c)


def attend(q, k, v, heads: int, mask=None):
    """Multi-head scaled dot-product attention on already-projected q (..., Lq, W), k, v (..., Lk, W).

    mask: optional boolean (..., Lk), True = attend.
    """
    return attend_parts(q, [(k, v)], heads, mask)


def attend_parts(q, kvs, heads: int, mask=None):
    """`attend` over the concatenation of several key/value sets [(k1, v1), (k2, v2), ...] without
    concatenating them: one joint softmax over all keys. Under `vmap`, a set that is not batched
    (e.g. context frames shared by every candidate) stays unbatched, so its logits are one large
    matmul over all queries instead of one small matmul per candidate. mask: as `attend`'s, for a
    single key/value set.

    Laid out for the CPU, where the (Lq, Lk) logits' memory passes, not the FLOPs, are what
    attention costs: q, k, v go heads-major (..., h, L, d) before
    both matmuls, so each is a plain batched GEMM and XLA transposes no logits; 1/sqrt(d) scales
    q, not the logits; the softmax is normalised after the value matmul (sum_k e_qk v_k /
    sum_k e_qk, as flash attention does), on (Lq, d) instead of (Lq, Lk). On the 2-core Intel
    Xeon VM this layout runs the cpu preset's world-model rollout in 0.705x the time of the
    textbook one (softmax over the logits, then the value matmul; docs/performance.md).
    """
    *lead, lq, width = q.shape
    hd = width // heads
    qh = jnp.swapaxes((q * (1.0 / math.sqrt(hd))).reshape(*lead, lq, heads, hd), -2, -3)  # (..., h, q, d)
    if mask is not None and len(kvs) != 1:
        raise ValueError("attend_parts: a mask needs exactly one key/value set")
    logits, vhs = [], []
    for k, v in kvs:
        kh = jnp.swapaxes(k.reshape(*k.shape[:-2], k.shape[-2], heads, hd), -2, -3)  # (..., h, k, d)
        vhs.append(jnp.swapaxes(v.reshape(*v.shape[:-2], v.shape[-2], heads, hd), -2, -3))
        # softmax in float32 even when q/k/v are bfloat16 (mixed precision); a no-op for float32
        lg = jnp.einsum("...hqd,...hkd->...hqk", qh, kh).astype(jnp.float32)
        if mask is not None:
            lg = jnp.where(mask[..., None, None, :], lg, jnp.finfo(lg.dtype).min)
        logits.append(lg)
    m = functools.reduce(jnp.maximum, [jnp.max(lg, axis=-1, keepdims=True) for lg in logits])
    m = jax.lax.stop_gradient(m)
    es = [jnp.exp(lg - m) for lg in logits]
    denom = functools.reduce(jnp.add, [jnp.sum(e, axis=-1) for e in es])  # (..., h, q)
    out = functools.reduce(jnp.add, [jnp.einsum("...hqk,...hkd->...hqd", e.astype(vh.dtype), vh)
                                     .astype(jnp.float32) for e, vh in zip(es, vhs)])
    out = jnp.swapaxes(out / denom[..., None], -2, -3)  # (..., q, h, d)
    return out.astype(q.dtype).reshape(*lead, lq, width)


class SelfAttention(nn.Module):
    width: int
    heads: int

    @nn.compact
    def __call__(self, x, mask=None):
        qkv = nn.Dense(3 * self.width, name="qkv")(x)
        q, k, v = jnp.split(qkv, 3, axis=-1)
        return nn.Dense(self.width, name="out")(attend(q, k, v, self.heads, mask))


class PreNormBlock(nn.Module):
    """Pre-norm transformer encoder block: x + MHA(LN x); x + FF(LN x) (torch norm_first=True)."""

    width: int
    heads: int
    ff_dim: int

    @nn.compact
    def __call__(self, x, mask=None):
        x = x + SelfAttention(self.width, self.heads, name="attn")(nn.LayerNorm(1e-5, name="ln1")(x), mask)
        h = nn.LayerNorm(1e-5, name="ln2")(x)
        h = nn.Dense(self.ff_dim, name="ff1")(h)
        h = nn.Dense(self.width, name="ff2")(gelu_exact(h))
        return x + h


def count_params(tree) -> int:
    """Number of scalars in a pytree of arrays or ShapeDtypeStructs."""
    return int(sum(math.prod(x.shape) for x in jax.tree_util.tree_leaves(tree)))


# XLA options for functions that run once (parameter initialisation, tests): a parameter init is
# mostly per-parameter random-number graphs whose optimised compile dominates (e.g. ~4x slower for
# the NoMaD encoder on CPU); results are the same at any optimisation level.
FAST_COMPILE_OPTIONS = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def jit_fast_compile(fn, **jit_kwargs):
    """`jax.jit` with cheap-compile XLA options: for run-once functions (inits), not hot paths."""
    fast = jax.jit(fn, compiler_options=FAST_COMPILE_OPTIONS, **jit_kwargs)
    plain = jax.jit(fn, **jit_kwargs)

    def call(*args, **kwargs):
        try:
            return fast(*args, **kwargs)
        except Exception:  # noqa: BLE001 - e.g. an XLA build that rejects the options: compile plainly;
            return plain(*args, **kwargs)  # a genuine error in `fn` is raised again from here

    return call
