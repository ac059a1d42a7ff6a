"""DDPM / DDIM as pure functions over a `Schedule` pytree.

The diffusion policy uses the full K-step DDPM chain exactly as diffusers'
`DDPMScheduler(beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon",
variance_type="fixed_small")` does, so that weights and behaviour carry over step for step; the
world model uses a respaced deterministic DDIM (eta = 0) chain. Every function is jit/vmap
friendly: timesteps may be traced ints, the random draws come in as arrays or from an explicit key,
and a whole reverse chain is one `lax.scan`.
"""

from __future__ import annotations

import math
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

BETA_SCHEDULES = ("squaredcos_cap_v2", "linear")
TIMESTEP_SPACINGS = ("trailing", "leading")
# What a network predicts (diffusers' `prediction_type`): the noise, the clean sample, or
# v = sqrt(ab) eps - sqrt(1 - ab) x0 (Salimans & Ho 2022).
PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


class Schedule(NamedTuple):
    """Per-timestep tables (float32, shape (T,)). T is static: `schedule.betas.shape[0]`.

    `alphas_cumprod_prev[t]` is alpha_bar_{t-1} with 1.0 at t = 0. The posterior tables give
    q(x_{t-1} | x_t, x0) = N(x0_coef * x0 + xt_coef * x_t, posterior_std^2), computed with
    diffusers' operation order (beta_t recomputed as 1 - alpha_bar_t / alpha_bar_{t-1}).
    """

    betas: jax.Array
    alphas: jax.Array
    alphas_cumprod: jax.Array
    alphas_cumprod_prev: jax.Array
    sqrt_alphas_cumprod: jax.Array
    sqrt_one_minus_alphas_cumprod: jax.Array
    posterior_x0_coef: jax.Array
    posterior_xt_coef: jax.Array
    posterior_variance: jax.Array  # max(var, 1e-20), diffusers' fixed_small clamp
    posterior_std: jax.Array

    @property
    def num_train_timesteps(self) -> int:
        return self.betas.shape[0]


def _cosine_alpha_bar(t: float) -> float:
    return math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2


def make_schedule(num_train_timesteps: int = 10, beta_schedule: str = "squaredcos_cap_v2") -> Schedule:
    """Build the tables. Betas are computed in float64 and cast to float32 (as diffusers does);
    everything after the cast is float32 arithmetic, so the tables match torch float32."""
    if not isinstance(num_train_timesteps, (int, np.integer)) or num_train_timesteps < 1:
        raise ValueError(f"num_train_timesteps must be a positive int, got {num_train_timesteps!r}")
    T = int(num_train_timesteps)
    if beta_schedule == "squaredcos_cap_v2":
        betas64 = [min(1.0 - _cosine_alpha_bar((i + 1) / T) / _cosine_alpha_bar(i / T), 0.999)
                   for i in range(T)]
        betas = np.asarray(betas64, dtype=np.float32)
    elif beta_schedule == "linear":
        # torch.linspace in float32: start + i * step, with step = (end - start) / (T - 1)
        betas = np.linspace(1e-4, 0.02, T, dtype=np.float64).astype(np.float32)
    else:
        raise ValueError(f"beta_schedule must be one of {BETA_SCHEDULES}, got {beta_schedule!r}")

    f32 = np.float32
    alphas = (f32(1.0) - betas).astype(f32)
    ab = np.cumprod(alphas, dtype=f32)
    ab_prev = np.concatenate([np.ones(1, f32), ab[:-1]]).astype(f32)
    beta_prod = f32(1.0) - ab
    beta_prod_prev = f32(1.0) - ab_prev
    cur_alpha = ab / ab_prev
    cur_beta = f32(1.0) - cur_alpha
    x0_coef = np.sqrt(ab_prev) * cur_beta / beta_prod
    xt_coef = np.sqrt(cur_alpha) * beta_prod_prev / beta_prod
    var = np.maximum(beta_prod_prev / beta_prod * cur_beta, f32(1e-20))
    tables = dict(
        betas=betas, alphas=alphas, alphas_cumprod=ab, alphas_cumprod_prev=ab_prev,
        sqrt_alphas_cumprod=np.sqrt(ab), sqrt_one_minus_alphas_cumprod=np.sqrt(beta_prod),
        posterior_x0_coef=x0_coef, posterior_xt_coef=xt_coef,
        posterior_variance=var, posterior_std=np.sqrt(var),
    )
    return Schedule(**{k: jnp.asarray(np.asarray(v, dtype=f32)) for k, v in tables.items()})


def _per_sample(table: jax.Array, t, x: jax.Array) -> jax.Array:
    """Gather table[t] and broadcast over x: t is a scalar or a (B,) vector over x's leading dim."""
    v = table[t]
    if v.ndim == 0:
        return v
    return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def _check_timesteps(t, x, name: str = "timestep", num_timesteps: int | None = None) -> None:
    nd = jnp.ndim(t)
    if nd > 1 or (nd == 1 and (x.ndim == 0 or jnp.shape(t)[0] != x.shape[0])):
        raise ValueError(f"{name} must be a scalar or a (B,) vector over the leading dim of the "
                         f"sample {x.shape}, got shape {jnp.shape(t)}")
    if not jnp.issubdtype(jnp.result_type(t), jnp.integer):
        raise ValueError(f"{name} must be an integer, got dtype {jnp.result_type(t)}")
    if num_timesteps is not None and isinstance(t, (int, np.integer, np.ndarray)):  # concrete values only
        if np.any(np.asarray(t) < 0) or np.any(np.asarray(t) >= num_timesteps):
            raise ValueError(f"{name} must be in [0, {num_timesteps - 1}], got {t}")


def add_noise(schedule: Schedule, original: jax.Array, noise: jax.Array, timesteps) -> jax.Array:
    """q(x_t | x_0): sqrt(ab_t) x0 + sqrt(1 - ab_t) noise (the forward process used in training)."""
    if original.shape != noise.shape:
        raise ValueError(f"original {original.shape} and noise {noise.shape} must have one shape")
    _check_timesteps(timesteps, original, "timesteps", schedule.num_train_timesteps)
    return _add_noise(schedule, original, noise, timesteps)


@jax.jit
def _add_noise(schedule, original, noise, timesteps):
    return (_per_sample(schedule.sqrt_alphas_cumprod, timesteps, original) * original
            + _per_sample(schedule.sqrt_one_minus_alphas_cumprod, timesteps, original) * noise)


def predict_x0(schedule: Schedule, model_output: jax.Array, timestep, sample: jax.Array,
               clip_sample: bool = True) -> jax.Array:
    """x0 from an epsilon prediction: (x_t - sqrt(1 - ab_t) eps) / sqrt(ab_t), optionally in [-1, 1]."""
    x0, _ = x0_and_eps(schedule, model_output, timestep, sample, "epsilon")
    return jnp.clip(x0, -1.0, 1.0) if clip_sample else x0


def step(schedule: Schedule, model_output: jax.Array, timestep, sample: jax.Array, noise: jax.Array,
         clip_sample: bool = True) -> jax.Array:
    """One reverse DDPM step x_t -> x_{t-1} (diffusers' `DDPMScheduler.step`, epsilon prediction,
    fixed-small variance), with the random draw passed in as `noise`; no noise is added at t = 0,
    so the last step returns clip(x0) exactly. `timestep` may be a traced int (scalar or (B,))."""
    if model_output.shape != sample.shape or noise.shape != sample.shape:
        raise ValueError(f"model_output {model_output.shape}, sample {sample.shape} and noise "
                         f"{noise.shape} must have one shape")
    _check_timesteps(timestep, sample, num_timesteps=schedule.num_train_timesteps)
    return _step(schedule, model_output, timestep, sample, noise, clip_sample)


@partial(jax.jit, static_argnames="clip_sample")
def _step(schedule, model_output, timestep, sample, noise, clip_sample):
    x0 = predict_x0(schedule, model_output, timestep, sample, clip_sample)
    mean = (_per_sample(schedule.posterior_x0_coef, timestep, sample) * x0
            + _per_sample(schedule.posterior_xt_coef, timestep, sample) * sample)
    std = _per_sample(schedule.posterior_std, timestep, sample)
    t_pos = jnp.asarray(timestep) > 0
    t_pos = t_pos.reshape(t_pos.shape + (1,) * (sample.ndim - t_pos.ndim))
    return mean + jnp.where(t_pos, std * noise, 0.0)


def draw_chain_noise(key: jax.Array, num_steps: int, shape) -> jax.Array:
    """Per-step noises (num_steps, *shape) for `sample(noises=...)`; row i is used by the i-th
    reverse step (t = K-1-i). Fixing them gives common random numbers: x_T -> x_0 deterministic."""
    return jax.random.normal(key, (num_steps, *tuple(shape)), jnp.float32)


def sample(schedule: Schedule, eps_fn: Callable[[jax.Array, jax.Array], jax.Array], x_T: jax.Array,
           key: jax.Array | None = None, noises: jax.Array | None = None,
           clip_sample: bool = True) -> jax.Array:
    """The whole DDPM reverse chain t = K-1 .. 0 as one `lax.scan`.

    `eps_fn(x, t)` gets the current sample and the scalar int32 timestep and returns epsilon.
    Give exactly one of `noises` ((K, *x_T.shape), row i for the i-th step; the t = 0 row is
    unused) or `key` (noises drawn with `draw_chain_noise`).
    """
    K = schedule.num_train_timesteps
    if (key is None) == (noises is None):
        raise ValueError("give exactly one of key= or noises=")
    if noises is None:
        noises = draw_chain_noise(key, K, x_T.shape).astype(x_T.dtype)
    if noises.shape != (K, *x_T.shape):
        raise ValueError(f"noises must have shape (K={K}, *x_T.shape={x_T.shape}), got {noises.shape}")
    ts = jnp.arange(K - 1, -1, -1, dtype=jnp.int32)

    def body(x, inp):
        t, z = inp
        return step(schedule, eps_fn(x, t), t, x, z, clip_sample), None

    x0, _ = jax.lax.scan(body, x_T, (ts, noises))
    return x0


def _check_prediction_type(prediction_type: str) -> None:
    if prediction_type not in PREDICTION_TYPES:
        raise ValueError(f"prediction_type must be one of {PREDICTION_TYPES}, got {prediction_type!r}")


def training_target(schedule: Schedule, x0: jax.Array, noise: jax.Array, timesteps,
                    prediction_type: str = "epsilon") -> jax.Array:
    """What the network regresses on for `prediction_type` (diffusers' `get_velocity` for v)."""
    _check_prediction_type(prediction_type)
    if prediction_type == "epsilon":
        return noise
    if prediction_type == "sample":
        return x0
    return (_per_sample(schedule.sqrt_alphas_cumprod, timesteps, x0) * noise
            - _per_sample(schedule.sqrt_one_minus_alphas_cumprod, timesteps, x0) * x0)


def x0_and_eps(schedule: Schedule, model_output: jax.Array, timestep, sample: jax.Array,
               prediction_type: str = "epsilon") -> tuple[jax.Array, jax.Array]:
    """(x0, eps) implied by a model output at x_t = sample (no clipping).

    epsilon: x0 = (x_t - s1 eps) / s0; sample: eps = (x_t - s0 x0) / s1; v: x0 = s0 x_t - s1 v,
    eps = s1 x_t + s0 v, with s0 = sqrt(ab_t), s1 = sqrt(1 - ab_t). Only "epsilon" divides by s0,
    which amplifies the net's error by 1 / s0 (~160x at t = 999 of the linear schedule)."""
    _check_prediction_type(prediction_type)
    s0 = _per_sample(schedule.sqrt_alphas_cumprod, timestep, sample)
    s1 = _per_sample(schedule.sqrt_one_minus_alphas_cumprod, timestep, sample)
    if prediction_type == "epsilon":
        return (sample - s1 * model_output) / s0, model_output
    if prediction_type == "sample":
        return model_output, (sample - s0 * model_output) / s1
    return s0 * sample - s1 * model_output, s1 * sample + s0 * model_output


def ddim_timesteps(num_train_timesteps: int, num_steps: int, spacing: str = "trailing") -> np.ndarray:
    """Evenly spaced timesteps of a respaced chain, descending (a static numpy int32 array).

    "trailing" (default; diffusers' `timestep_spacing="trailing"`): round(arange(T, 0, -T/n)) - 1,
    which starts at t = T-1, where x_T ~ N(0, I) really is the model's input (T=1000, n=5:
    999, 799, 599, 399, 199). "leading" (diffusers' DDIM default): arange(n) * (T // n) reversed
    (800, 600, 400, 200, 0), which starts the chain below T-1. With n == T both are T-1 .. 0.
    """
    if not (isinstance(num_steps, (int, np.integer)) and 1 <= num_steps <= num_train_timesteps):
        raise ValueError(f"num_steps must be an int in [1, {num_train_timesteps}], got {num_steps!r}")
    if spacing == "trailing":
        ts = np.round(np.arange(num_train_timesteps, 0, -num_train_timesteps / num_steps)) - 1
    elif spacing == "leading":
        ts = (np.arange(num_steps) * (num_train_timesteps // num_steps))[::-1]
    else:
        raise ValueError(f"spacing must be one of {TIMESTEP_SPACINGS}, got {spacing!r}")
    return np.asarray(ts, dtype=np.int32)


def ddim_sample(schedule: Schedule, eps_fn: Callable[[jax.Array, jax.Array], jax.Array], x_T: jax.Array,
                num_steps: int, clip_sample: bool = False, spacing: str = "trailing",
                prediction_type: str = "epsilon", unroll: bool = False) -> jax.Array:
    """Deterministic DDIM (eta = 0) over `ddim_timesteps(...)` as one `lax.scan`; the last step
    goes to alpha_bar_prev = 1, i.e. returns the x0 prediction. `eps_fn(x, t)` returns the model
    output of `prediction_type` (despite its name). With clipping, the model's eps is still used
    for the direction term (diffusers' `use_clipped_model_output=False`). `unroll=True` unrolls the
    scan at trace time (same values; fewer loop round trips on a GPU, longer compile)."""
    _check_prediction_type(prediction_type)
    ts = ddim_timesteps(schedule.num_train_timesteps, num_steps, spacing)
    ab = schedule.alphas_cumprod
    ab_prev = jnp.concatenate([ab[ts[1:]], jnp.ones((1,), ab.dtype)])

    def body(x, inp):
        t, a_prev = inp
        x0, eps = x0_and_eps(schedule, eps_fn(x, t), t, x, prediction_type)
        if clip_sample:
            x0 = jnp.clip(x0, -1.0, 1.0)
        return jnp.sqrt(a_prev) * x0 + jnp.sqrt(1.0 - a_prev) * eps, None

    x0, _ = jax.lax.scan(body, x_T, (jnp.asarray(ts), ab_prev), unroll=bool(unroll))
    return x0
