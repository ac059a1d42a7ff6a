"""EfficientNet-B0-style frame encoder (NoMaD baseline), GroupNorm instead of BatchNorm.

Stem conv3x3/2 (32) -> MBConv stages (B0 table below; expansion conv1x1, depthwise conv kxk,
squeeze-excitation with ratio 0.25 of the block input, projection conv1x1, identity skip when
stride 1 and in == out) -> head conv1x1 (1280) -> global average pool -> Linear(encoding_size).
Width and depth multipliers scale channels (rounded to multiples of 8, as EfficientNet's
`round_filters`) and repeats (ceil). Activations: SiLU (swish). GroupNorm groups = channels // 16
(NoMaD's `replace_bn_with_gn`), reduced to a divisor of the channels when needed. No
drop-connect (the baseline trains without it).

The depthwise convolutions are written as k*k shifted, per-channel-scaled slices of the padded
input (`DepthwiseConv`) rather than `lax.conv` with `feature_group_count`: XLA's grouped-conv
backward pass on GPU is as slow as a dense conv (jax-ml/jax#13800), and training NoMaD ran at
~3.5 s per step on an H100 with it. The shifted form is elementwise, fuses, and has the same
parameters as `nn.Conv(..., feature_group_count=C)` (kernel (k, k, 1, C)).
"""

from __future__ import annotations

import math

import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.layers import safe_groups

# (expand ratio, kernel, stride, out channels, repeats) for B0; stem 32, head 1280
B0_STAGES = (
    (1, 3, 1, 16, 1),
    (6, 3, 2, 24, 2),
    (6, 5, 2, 40, 2),
    (6, 3, 2, 80, 3),
    (6, 5, 1, 112, 3),
    (6, 5, 2, 192, 4),
    (6, 3, 1, 320, 1),
)


def round_filters(c: int, width_mult: float, divisor: int = 8) -> int:
    c = c * width_mult
    new = max(divisor, int(c + divisor / 2) // divisor * divisor)
    if new < 0.9 * c:
        new += divisor
    return int(new)


def round_repeats(r: int, depth_mult: float) -> int:
    return int(math.ceil(depth_mult * r))


class DepthwiseConv(nn.Module):
    """Depthwise k x k convolution, symmetric padding k // 2, no bias: (B, H, W, C) -> (B, H', W', C)."""

    kernel: int
    stride: int = 1

    @nn.compact
    def __call__(self, x):
        k, s, c = self.kernel, self.stride, x.shape[-1]
        w = self.param("kernel", nn.initializers.lecun_normal(), (k, k, 1, c), jnp.float32)
        p = k // 2
        xp = jnp.pad(x, ((0, 0), (p, p), (p, p), (0, 0)))
        ho = (x.shape[-3] + 2 * p - k) // s + 1
        wo = (x.shape[-2] + 2 * p - k) // s + 1
        out = jnp.zeros(x.shape[:-3] + (ho, wo, c), x.dtype)
        for i in range(k):  # k*k static slices: unrolled at trace time, fused by XLA
            for j in range(k):
                out = out + xp[:, i:i + s * (ho - 1) + 1:s, j:j + s * (wo - 1) + 1:s, :] * w[i, j, 0]
        return out


def _gn(c: int, name: str):
    return nn.GroupNorm(num_groups=safe_groups(c, max(1, c // 16)), epsilon=1e-5,
                        reduction_axes=(-3, -2, -1), use_fast_variance=False, name=name)


class MBConv(nn.Module):
    in_ch: int
    out_ch: int
    expand: int
    kernel: int
    stride: int

    @nn.compact
    def __call__(self, x):
        inp = x
        mid = self.in_ch * self.expand
        if self.expand != 1:
            x = nn.silu(_gn(mid, "expand_norm")(nn.Conv(mid, (1, 1), use_bias=False, name="expand_conv")(x)))
        k, s = self.kernel, self.stride
        # symmetric padding k // 2 (torchvision's EfficientNet)
        x = DepthwiseConv(k, s, name="dw_conv")(x)
        x = nn.silu(_gn(mid, "dw_norm")(x))
        # squeeze-excitation, ratio 0.25 of the block input channels
        se = max(1, int(self.in_ch * 0.25))
        z = jnp.mean(x, axis=(-3, -2), keepdims=True)
        z = nn.Conv(mid, (1, 1), name="se_expand")(nn.silu(nn.Conv(se, (1, 1), name="se_reduce")(z)))
        x = x * nn.sigmoid(z)
        x = _gn(self.out_ch, "project_norm")(nn.Conv(self.out_ch, (1, 1), use_bias=False, name="project_conv")(x))
        if self.stride == 1 and self.in_ch == self.out_ch:
            x = x + inp
        return x


class EfficientNetEncoder(nn.Module):
    """images (..., S, S, 3) float (ImageNet-normalised) -> (..., encoding_size)."""

    width_mult: float = 1.0
    depth_mult: float = 1.0
    encoding_size: int = 256

    @nn.compact
    def __call__(self, x):
        lead = x.shape[:-3]
        x = x.reshape((-1,) + x.shape[-3:])
        stem = round_filters(32, self.width_mult)
        x = nn.Conv(stem, (3, 3), strides=(2, 2), padding=1, use_bias=False, name="stem_conv")(x)
        x = nn.silu(_gn(stem, "stem_norm")(x))
        c_in = stem
        n = 0
        for expand, k, s, c, r in B0_STAGES:
            c_out = round_filters(c, self.width_mult)
            for j in range(round_repeats(r, self.depth_mult)):
                x = MBConv(c_in, c_out, expand, k, s if j == 0 else 1, name=f"block{n}")(x)
                c_in = c_out
                n += 1
        head = round_filters(1280, self.width_mult)
        x = nn.silu(_gn(head, "head_norm")(nn.Conv(head, (1, 1), use_bias=False, name="head_conv")(x)))
        x = jnp.mean(x, axis=(-3, -2))  # (B, head)
        x = nn.Dense(self.encoding_size, name="compress")(x)
        return x.reshape(lead + (self.encoding_size,))
