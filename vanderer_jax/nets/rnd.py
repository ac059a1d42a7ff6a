"""Random Network Distillation over latents (the DP-RND baseline's novelty score).

A fixed, randomly initialised target net f and a trained predictor g map a latent (h, w, c) to a
64-d feature; novelty = ||g(s) - f(s)||^2. Both: conv3x3/2 (32) -> LeakyReLU -> conv3x3/2 (64) ->
LeakyReLU -> flatten -> Linear; the target ends there (64), the predictor adds two more
Linear(256) + ReLU layers before its 64-d output (as in Burda et al., the predictor is deeper).
The online training of the predictor happens in guidance; `rnd_loss` is its objective.

  init_rnd(key, latent_shape) -> RNDParams(target, predictor)
  rnd_error(params, latents (..., h, w, c)) -> (...,) squared error
  rnd_error(target_params, predictor_params, latents) -> the same (guidance's spelling)
  rnd_loss(predictor_params, target_params, latents (B, h, w, c), mask=None) -> scalar
"""

from __future__ import annotations

from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import flax.linen as nn

from vanderer_jax.nets.layers import jit_fast_compile

RND_FEATURES = 64


class RNDParams(NamedTuple):
    target: Any
    predictor: Any


class RNDNet(nn.Module):
    predictor: bool
    features: int = RND_FEATURES

    @nn.compact
    def __call__(self, x):
        init = nn.initializers.orthogonal(jnp.sqrt(2.0))
        x = nn.leaky_relu(nn.Conv(32, (3, 3), strides=(2, 2), padding=1, kernel_init=init)(x))
        x = nn.leaky_relu(nn.Conv(64, (3, 3), strides=(2, 2), padding=1, kernel_init=init)(x))
        x = x.reshape(x.shape[:-3] + (-1,))
        if self.predictor:
            x = nn.relu(nn.Dense(256, kernel_init=init)(x))
            x = nn.relu(nn.Dense(256, kernel_init=init)(x))
        return nn.Dense(self.features, kernel_init=nn.initializers.orthogonal(1.0))(x)


_TARGET = RNDNet(predictor=False)
_PREDICTOR = RNDNet(predictor=True)


def init_rnd(key, latent_shape) -> RNDParams:
    latent_shape = tuple(int(s) for s in latent_shape)
    if len(latent_shape) != 3:
        raise ValueError(f"init_rnd expects latent_shape (h, w, c), got {latent_shape}")
    kt, kp = jax.random.split(key)
    x = jnp.zeros((1,) + latent_shape, jnp.float32)
    return jit_fast_compile(lambda kt, kp: RNDParams(_TARGET.init(kt, x), _PREDICTOR.init(kp, x)))(kt, kp)


def _flat(fn, latents):
    lead = latents.shape[:-3]
    y = fn(latents.reshape((-1,) + latents.shape[-3:]))
    return y.reshape(lead + y.shape[1:])


def _errors(predictor_params, target_params, latents):
    if latents.ndim < 3:
        raise ValueError(f"RND expects latents (..., h, w, c), got shape {tuple(latents.shape)}")
    tgt = jax.lax.stop_gradient(_flat(lambda a: _TARGET.apply(target_params, a), latents))
    pred = _flat(lambda a: _PREDICTOR.apply(predictor_params, a), latents)
    return jnp.sum((pred - tgt) ** 2, axis=-1)


def rnd_error(params, latents_or_predictor, latents=None):
    """Per-sample squared prediction error (...,) of latents (..., h, w, c).

    Two spellings: `rnd_error(RNDParams, latents)` or `rnd_error(target_params, predictor_params,
    latents)` (the latter differentiable w.r.t. the predictor, as guidance trains it online).
    """
    if latents is None:
        return _errors(params.predictor, params.target, latents_or_predictor)
    return _errors(latents_or_predictor, params, latents)


def rnd_loss(predictor_params, target_params, latents, mask=None):
    """Mean RND error over a batch (B, h, w, c), optionally over the entries where mask (B,) is True.

    Differentiate with respect to `predictor_params` (the target is fixed).
    """
    err = _errors(predictor_params, target_params, latents)
    if mask is None:
        return jnp.mean(err)
    m = mask.astype(err.dtype)
    return jnp.sum(err * m) / jnp.maximum(jnp.sum(m), 1.0)
