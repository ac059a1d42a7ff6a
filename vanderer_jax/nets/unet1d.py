"""ConditionalUnet1D (diffusion_policy's design) in flax linen, channels-last.

Input `sample` (..., H, input_dim), `timestep` scalar or (...,), `global_cond` (..., cond_dim).
Time embedding: sinusoidal(dsed) -> Linear(4 dsed) -> Mish -> Linear(dsed); the FiLM condition is
concat(time emb, global cond). Residual blocks: Conv1d -> GroupNorm -> Mish twice, FiLM bias (and
scale if `cond_predict_scale`) after the first, 1x1 residual conv when channels change. Down: two
residual blocks per level + stride-2 conv (not at the last level); mid: two blocks; up: concat skip,
two blocks, ConvTranspose1d(4, 2, 1); final Conv1dBlock + 1x1 conv.

Every convolution is `Conv1D`: the same parameters as flax's `nn.Conv` / `nn.ConvTranspose`
(so weights are interchangeable), computed as one GEMM over the k shifted copies of the input
(im2col). The sequences are 8-16 long and the channels 32-256, where XLA's CPU convolution is
slow: on the 2-core Intel Xeon VM the cpu preset's DP sampling takes 54 ms in the GEMM form
against 138 ms with `lax.conv` (docs/performance.md).
"""

from __future__ import annotations

from typing import Sequence

import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.layers import dp_sinusoidal_embedding, group_norm, mish


class Conv1D(nn.Module):
    """1-D convolution over axis -2 of (..., L, C_in), as `nn.Conv(features, (k,), strides=(s,),
    padding=((lo, hi),))` computes it, or with `transpose=True` as `nn.ConvTranspose` (the input
    dilated by the stride, the kernel not flipped). Parameters `kernel` (k, C_in, features) and
    `bias` (features,), initialised as flax's."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: tuple[int, int] = (0, 0)
    transpose: bool = False

    @nn.compact
    def __call__(self, x):
        k, s = self.kernel_size, self.stride
        cin = x.shape[-1]
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, cin, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        if self.transpose and s > 1:  # lhs dilation: s - 1 zeros between the samples
            length = x.shape[-2]
            xd = jnp.zeros((*x.shape[:-2], (length - 1) * s + 1, cin), x.dtype)
            x, s = xd.at[..., ::s, :].set(x), 1
        pad = [(0, 0)] * (x.ndim - 2) + [tuple(self.padding), (0, 0)]
        xp = jnp.pad(x, pad) if any(self.padding) else x
        out_len = (xp.shape[-2] - k) // s + 1
        if k == 1 and s == 1:
            cols = xp
        else:
            cols = jnp.concatenate([xp[..., i:i + s * (out_len - 1) + 1:s, :] for i in range(k)], axis=-1)
        return cols @ kernel.reshape(k * cin, self.features) + bias


class Conv1dBlock(nn.Module):
    features: int
    kernel_size: int
    n_groups: int

    @nn.compact
    def __call__(self, x):
        p = self.kernel_size // 2
        x = Conv1D(self.features, self.kernel_size, padding=(p, p), name="conv")(x)
        x = group_norm(self.features, self.n_groups, spatial_dims=1, name="norm")(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    features: int
    kernel_size: int
    n_groups: int
    cond_predict_scale: bool = False

    @nn.compact
    def __call__(self, x, cond):
        out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block0")(x)
        n = 2 * self.features if self.cond_predict_scale else self.features
        film = nn.Dense(n, name="cond_encoder")(mish(cond))[..., None, :]  # broadcast over H
        if self.cond_predict_scale:
            scale, bias = jnp.split(film, 2, axis=-1)
            out = scale * out + bias
        else:
            out = out + film
        out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block1")(out)
        if x.shape[-1] != self.features:
            x = Conv1D(self.features, 1, name="residual_conv")(x)
        return out + x


class ConditionalUnet1D(nn.Module):
    input_dim: int
    down_dims: Sequence[int] = (64, 128, 256)
    kernel_size: int = 3
    n_groups: int = 8
    time_embed_dim: int = 256
    cond_predict_scale: bool = False

    @nn.compact
    def __call__(self, sample, timestep, global_cond):
        lead = sample.shape[:-2]
        t = jnp.broadcast_to(jnp.asarray(timestep, jnp.float32), lead)
        temb = dp_sinusoidal_embedding(t, self.time_embed_dim)
        temb = nn.Dense(4 * self.time_embed_dim, name="time_mlp0")(temb)
        temb = nn.Dense(self.time_embed_dim, name="time_mlp1")(mish(temb))
        cond = jnp.concatenate([temb, jnp.broadcast_to(global_cond, (*lead, global_cond.shape[-1]))], -1)

        def res(features, name):
            return ConditionalResidualBlock1D(features, self.kernel_size, self.n_groups,
                                              self.cond_predict_scale, name=name)

        dims = tuple(self.down_dims)
        x = sample
        skips = []
        for i, d in enumerate(dims):
            x = res(d, f"down{i}_res0")(x, cond)
            x = res(d, f"down{i}_res1")(x, cond)
            skips.append(x)
            if i < len(dims) - 1:
                x = Conv1D(d, 3, stride=2, padding=(1, 1), name=f"down{i}_downsample")(x)
        x = res(dims[-1], "mid0")(x, cond)
        x = res(dims[-1], "mid1")(x, cond)
        # up levels: for (dim_in, dim_out) in reversed(in_out[1:]) -> blocks to dim_in, then upsample
        for j, i in enumerate(range(len(dims) - 1, 0, -1)):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = res(dims[i - 1], f"up{j}_res0")(x, cond)
            x = res(dims[i - 1], f"up{j}_res1")(x, cond)
            # torch ConvTranspose1d(k=4, s=2, p=1) == lhs-dilated conv with padding k-1-p = 2
            x = Conv1D(dims[i - 1], 4, stride=2, padding=(2, 2), transpose=True, name=f"up{j}_upsample")(x)
        x = Conv1dBlock(dims[0], self.kernel_size, self.n_groups, name="final_block")(x)
        return Conv1D(self.input_dim, 1, name="final_conv")(x)


def unet_from_config(cfg, input_dim: int = 2) -> ConditionalUnet1D:
    """The UNet of a PolicyConfig or NoMaDConfig."""
    return ConditionalUnet1D(input_dim=input_dim, down_dims=tuple(cfg.down_dims), kernel_size=cfg.kernel_size,
                             n_groups=cfg.n_groups, time_embed_dim=cfg.time_embed_dim,
                             cond_predict_scale=getattr(cfg, "cond_predict_scale", False))
