"""The navigation world model (NWM-style CDiT over VAE latents) as pure functions.

  init_world_model(key, cfg, latent_shape) -> params
  wm_loss(params, cfg, context, action, offset, target, key) -> (loss, aux)
  predict(params, cfg, context_latents, action, offset, key) -> latent
  rollout(params, cfg, context_latents, waypoints, key, rollout_stride=1) -> future latents
  rollout_actions(waypoints, rollout_stride=1) -> the (dx, dy, dyaw) of each rollout step

Actions enter in metres / radians, robot frame of the pose they start from (x forward, y left);
the net sees (dx / action_scale, dy / action_scale, dyaw). `offset` is the time offset of the
target in policy calls (1..max_offset). Training: `cfg.prediction_type` (v-prediction by default;
NWM's epsilon is selectable) with the `cfg.beta_schedule` ("linear") schedule of
`cfg.num_train_timesteps` steps. Sampling: `ddpm.ddim_sample`,
deterministic, respaced to `cfg.sample_steps`, no clipping (latents are not bounded). The context's
cross-attention keys/values are computed once per world-model call (per frame, see
`nets/cdit.py`) and reused by every denoising step.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax import ddpm
from vanderer_jax.config import WorldModelConfig
from vanderer_jax.nets.cdit import CDiT, cdit_from_config
from vanderer_jax.nets.layers import jit_fast_compile

_MIN_SEGMENT = 1e-6  # metres; shorter rollout segments keep the previous heading


def _check_latent_shape(cfg: WorldModelConfig, latent_shape):
    latent_shape = tuple(int(s) for s in latent_shape)
    if len(latent_shape) != 3:
        raise ValueError(f"latent_shape must be (h, w, c), got {latent_shape}")
    h, w, _ = latent_shape
    if h % cfg.patch_size or w % cfg.patch_size:
        raise ValueError(f"latent (h, w) = ({h}, {w}) must divide by WorldModelConfig.patch_size={cfg.patch_size}")
    return latent_shape


def _model(cfg: WorldModelConfig, latent_shape) -> CDiT:
    return cdit_from_config(cfg, latent_shape)


def _schedule(cfg: WorldModelConfig):
    return ddpm.make_schedule(cfg.num_train_timesteps, cfg.beta_schedule)


def _norm_action(cfg: WorldModelConfig, action):
    a = jnp.asarray(action, jnp.float32)
    return jnp.concatenate([a[..., :2] / cfg.action_scale, a[..., 2:]], axis=-1)


def _check_context(cfg: WorldModelConfig, context, batched: bool):
    f = cfg.context_frames
    nd = 5 if batched else 4
    if context.ndim != nd or context.shape[-4] != f:
        want = "(B, " if batched else "("
        raise ValueError(f"context latents must have shape {want}{f}, h, w, c) (oldest first), "
                         f"got {tuple(context.shape)}")
    _check_latent_shape(cfg, context.shape[-3:])


def init_world_model(key, cfg: WorldModelConfig, latent_shape):
    """Fresh CDiT parameters for latents of shape `latent_shape` (h, w, c)."""
    latent_shape = _check_latent_shape(cfg, latent_shape)
    f = cfg.context_frames
    model = _model(cfg, latent_shape)
    init = lambda k: model.init(  # noqa: E731
        k, jnp.zeros((1,) + latent_shape), jnp.zeros((1,), jnp.int32),
        jnp.zeros((1, f) + latent_shape), jnp.zeros((1, 3)), jnp.ones((1,), jnp.float32))
    return jit_fast_compile(init)(key)  # one cheap compile beats op-by-op initialisation


def wm_loss(params, cfg: WorldModelConfig, context, action, offset, target, key):
    """DDPM loss of a batch (MSE to the `cfg.prediction_type` target: eps, x0 or v).

    context (B, F, h, w, c), action (B, 3) (dx, dy metres, dyaw radians), offset (B,) int,
    target (B, h, w, c) -> (loss, {"loss": loss}).
    """
    _check_context(cfg, context, batched=True)
    b = context.shape[0]
    latent_shape = tuple(context.shape[-3:])
    for name, arr, want in (("action", action, (b, 3)), ("offset", offset, (b,)),
                            ("target", target, (b,) + latent_shape)):
        if tuple(jnp.shape(arr)) != want:
            raise ValueError(f"wm_loss: {name} must have shape {want}, got {tuple(jnp.shape(arr))}")
    sched = _schedule(cfg)
    k_t, k_n = jax.random.split(key)
    t = jax.random.randint(k_t, (b,), 0, cfg.num_train_timesteps, dtype=jnp.int32)
    noise = jax.random.normal(k_n, target.shape, jnp.float32)
    x_t = ddpm.add_noise(sched, jnp.asarray(target, jnp.float32), noise, t)
    pred = _model(cfg, latent_shape).apply(params, x_t, t, jnp.asarray(context, jnp.float32),
                                           _norm_action(cfg, action), jnp.asarray(offset, jnp.float32))
    want = ddpm.training_target(sched, jnp.asarray(target, jnp.float32), noise, t, cfg.prediction_type)
    loss = jnp.mean((pred - want) ** 2)
    return loss, {"loss": loss}


def _sample_from_kv(params, cfg, model, kv, action_norm, offset, key, latent_shape):
    sched = _schedule(cfg)
    off = jnp.asarray(offset, jnp.float32)

    def eps_fn(x, t):
        return model.apply(params, x, t, kv, action_norm, off, method=CDiT.denoise)

    x_T = jax.random.normal(key, latent_shape, jnp.float32)
    return ddpm.ddim_sample(sched, eps_fn, x_T, cfg.sample_steps, clip_sample=False,
                            prediction_type=cfg.prediction_type, unroll=cfg.unroll)


def predict(params, cfg: WorldModelConfig, context_latents, action, offset, key):
    """One world-model call: context (F, h, w, c), action (3,) (dx, dy m, dyaw rad), offset (int,
    policy calls), key (the initial noise) -> predicted latent (h, w, c). Deterministic DDIM with
    cfg.sample_steps steps; the context keys/values are computed once."""
    _check_context(cfg, context_latents, batched=False)
    if tuple(jnp.shape(action)) != (3,):
        raise ValueError(f"predict: action must have shape (3,), got {tuple(jnp.shape(action))}")
    latent_shape = tuple(context_latents.shape[-3:])
    model = _model(cfg, latent_shape)
    kv = model.apply(params, jnp.asarray(context_latents, jnp.float32), method=CDiT.encode_context)
    return _sample_from_kv(params, cfg, model, kv, _norm_action(cfg, action), offset, key, latent_shape)


def _check_stride(cfg: WorldModelConfig, horizon: int, rollout_stride: int):
    if not isinstance(rollout_stride, (int, np.integer)) or rollout_stride < 1:
        raise ValueError(f"rollout_stride must be a positive int (static), got {rollout_stride!r}")
    if horizon % rollout_stride:
        raise ValueError(f"the number of waypoints H={horizon} must be divisible by rollout_stride={rollout_stride}")
    if rollout_stride > cfg.max_offset:
        raise ValueError(f"rollout_stride={rollout_stride} exceeds WorldModelConfig.max_offset={cfg.max_offset} "
                         "(the largest time offset the world model was trained on)")


def rollout_actions(waypoints, rollout_stride: int = 1):
    """Waypoints (..., H, 2) (metres, robot frame at the origin, heading 0) -> (..., H/stride, 3).

    Step i goes from pose p_i to q_i = waypoints[(i + 1) * stride - 1] (p_0 = origin, heading 0;
    p_{i+1} = q_i, heading atan2 of segment i in the origin frame). Its action is
    (dx, dy, atan2(dy, dx)) of the segment q_i - p_i expressed in the frame of p_i. A segment shorter
    than 1e-6 m keeps the previous heading and has dyaw 0 (gradients stay finite).
    """
    w = jnp.asarray(waypoints, jnp.float32)
    if w.ndim < 2 or w.shape[-1] != 2:
        raise ValueError(f"waypoints must have shape (..., H, 2), got {tuple(w.shape)}")
    s = int(rollout_stride)
    if s < 1 or w.shape[-2] % s:
        raise ValueError(f"the number of waypoints H={w.shape[-2]} must be divisible by rollout_stride={s}")
    q = w[..., s - 1::s, :]  # (..., n, 2)
    prev = jnp.concatenate([jnp.zeros_like(q[..., :1, :]), q[..., :-1, :]], axis=-2)
    d = q - prev
    valid = jnp.sum(d * d, axis=-1) > _MIN_SEGMENT ** 2
    sx = jnp.where(valid, d[..., 0], 1.0)
    sy = jnp.where(valid, d[..., 1], 0.0)
    seg_heading = jnp.where(valid, jnp.arctan2(sy, sx), 0.0)
    # heading of pose p_i: that of the last valid segment j < i (0 if none)
    n = q.shape[-2]
    idx = jnp.where(valid, jnp.arange(n), -1)
    last = jax.lax.cummax(idx, axis=idx.ndim - 1)  # last valid index <= i
    last_before = jnp.concatenate([jnp.full_like(last[..., :1], -1), last[..., :-1]], axis=-1)
    gathered = jnp.take_along_axis(seg_heading, jnp.maximum(last_before, 0), axis=-1)
    heading = jnp.where(last_before >= 0, gathered, 0.0)
    c, sn = jnp.cos(heading), jnp.sin(heading)
    lx = c * d[..., 0] + sn * d[..., 1]
    ly = -sn * d[..., 0] + c * d[..., 1]
    lxs = jnp.where(valid, lx, 1.0)
    lys = jnp.where(valid, ly, 0.0)
    dyaw = jnp.where(valid, jnp.arctan2(lys, lxs), 0.0)
    return jnp.stack([lx, ly, dyaw], axis=-1)


def rollout(params, cfg: WorldModelConfig, context_latents, waypoints, key, rollout_stride: int = 1):
    """Autoregressive imagination of a waypoint plan.

    context_latents (F, h, w, c) (oldest first, the current view last), waypoints (H, 2) metres in
    the robot frame, key -> future latents (H // rollout_stride, h, w, c): the predicted views at
    waypoints stride-1, 2 stride-1, ..., H-1. One `lax.scan` over the world-model steps (with
    `cfg.unroll`, a trace-time loop that keeps the real frames' keys/values shared); each step
    predicts with offset = rollout_stride and the action of `rollout_actions`, then the context
    window slides (oldest latent out, the prediction in). Only the new frame's keys/values are
    computed per step. Pure; vmap over candidates (waypoints, and keys or one shared key = common
    random numbers across candidates).
    """
    _check_context(cfg, context_latents, batched=False)
    if waypoints.ndim != 2 or waypoints.shape[-1] != 2:
        raise ValueError(f"rollout: waypoints must have shape (H, 2), got {tuple(waypoints.shape)} "
                         "(vmap over candidates)")
    _check_stride(cfg, waypoints.shape[0], rollout_stride)
    rollout_stride = int(rollout_stride)
    latent_shape = tuple(context_latents.shape[-3:])
    model = _model(cfg, latent_shape)
    actions = _norm_action(cfg, rollout_actions(waypoints, rollout_stride))  # (n, 3)
    n = actions.shape[0]
    keys = jax.random.split(key, n)
    fkv0 = model.apply(params, jnp.asarray(context_latents, jnp.float32), method=CDiT.frame_kv)

    if cfg.unroll:
        return _rollout_unrolled(params, cfg, model, fkv0, actions, keys, rollout_stride, latent_shape)

    def body(fkv, inp):
        a, k = inp
        kv = model.apply(params, fkv, method=CDiT.window_kv)
        pred = _sample_from_kv(params, cfg, model, kv, a, rollout_stride, k, latent_shape)
        new = model.apply(params, pred, method=CDiT.frame_kv)
        return jnp.concatenate([fkv[1:], new[None]], axis=0), pred

    _, preds = jax.lax.scan(body, fkv0, (actions, keys))
    return preds


def _rollout_unrolled(params, cfg, model, fkv0, actions, keys, rollout_stride, latent_shape):
    """`rollout`'s loop at trace time. The window's real context frames (the first F - i at step i)
    are kept apart from the predicted ones (`CDiT.window_kv_parts`): the real frames' keys/values
    do not depend on the candidate, so under the callers' vmap over candidates they stay
    unbatched and their cross-attention is one large matmul over all candidates' queries. On a GPU
    the straight-line graph also has no while loops (no per-iteration host round trip)."""
    real = [fkv0[j] for j in range(fkv0.shape[0])]  # shared by every candidate
    own = []  # the candidate's predicted frames' kv, newest last
    preds = []
    for i in range(actions.shape[0]):
        kv = model.apply(params, jnp.stack(real) if real else None, jnp.stack(own) if own else None,
                         method=CDiT.window_kv_parts)
        pred = _sample_from_kv(params, cfg, model, kv, actions[i], rollout_stride, keys[i], latent_shape)
        preds.append(pred)
        own.append(model.apply(params, pred, method=CDiT.frame_kv))
        if real:  # the window slides: the oldest frame, real while any is left, goes out
            real = real[1:]
        else:
            own = own[1:]
    return jnp.stack(preds)
