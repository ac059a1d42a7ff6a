"""Training windows at states the expert never drives, rendered at perturbed poses.

`data.recovery.perturbed_windows` picks open-road windows of the collected drives and turns and
shifts the car off its lane (up to the right curb), with recovery labels from there. This renders
their context views with the env's own renderer (`VandererEnv.render_pose`: the views a car at
those poses would see) and encodes them: with the VAE (`perturbed_latents`, the full trainer's
`train_policy_net(..., extra_train={"latents": ...})`), or on to the policy's frozen context
encoder (`perturbed_features`, for `freeze_context=True` and `extra_train={"features": ...}`).
"""

from __future__ import annotations

import jax
import numpy as np


def _check(pcfg, context_poses, town_index):
    poses = np.asarray(context_poses, np.float32)
    towns = np.asarray(town_index, np.int32)
    if poses.ndim != 3 or poses.shape[1] != pcfg.context_frames or poses.shape[2] != 3:
        raise ValueError(f"context_poses must be (n, {pcfg.context_frames}, 3), got {poses.shape}")
    if towns.shape != poses.shape[:1]:
        raise ValueError(f"town_index must be ({poses.shape[0]},), got {towns.shape}")
    return poses, towns


def _chunked(fn, consts, args, n: int, chunk: int, progress: bool):
    """fn(*consts, *chunk of args) over the leading axis of numpy `args`, jitted, in padded chunks
    of one compiled shape, each split over this process's local devices
    (`distributed.batch_parallel`)."""
    from vanderer_jax import distributed

    fn, n_dev = distributed.batch_parallel(fn, len(consts), len(args))
    chunk = distributed.round_up(chunk, n_dev)
    out = None
    it = range(0, n, chunk)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="perturbed windows", unit="chunk")
    for a in it:
        i = np.resize(np.arange(a, min(a + chunk, n)), chunk)
        y = np.asarray(fn(*consts, *[x[i] for x in args]))
        m = min(chunk, n - a)
        if out is None:
            out = np.zeros((n,) + y.shape[1:], np.float32)
        out[a:a + m] = y[:m]
    return out


def _render_encode(env, vae_cfg):
    from vanderer_jax.nets import vae as vae_net

    def latents(vae_params, t, ps):  # (B,), (B, C, 3) -> (B, C, h, w, c) scaled latents
        frames = jax.vmap(lambda ti, pc: jax.vmap(lambda q: env.render_pose(ti, q))(pc))(t, ps)
        b, c = frames.shape[:2]
        lat = vae_net.vae_encode(vae_params, vae_cfg, frames.reshape(b * c, *frames.shape[2:]))
        return lat.reshape(b, c, *lat.shape[1:])

    return latents


def perturbed_latents(env, vae_params, vae_cfg, pcfg, town_index, context_poses, chunk: int = 32,
                      progress: bool = False) -> np.ndarray:
    """(n, C, h, w, c) float32: the VAE latents of the views rendered at `context_poses` (n, C, 3)
    world poses (oldest first) in the env's towns `town_index` (n,); the full trainer's
    `extra_train["latents"]`."""
    poses, towns = _check(pcfg, context_poses, town_index)
    return _chunked(_render_encode(env, vae_cfg), (vae_params,), (towns, poses), len(poses), chunk, progress)


def perturbed_features(env, vae_params, vae_cfg, policy_params, pcfg, town_index, context_poses,
                       chunk: int = 32, progress: bool = False) -> np.ndarray:
    """(n, D) float32: the context encodings (by `policy_params`' encoder) of those views; the
    frozen-context trainer's `extra_train["features"]`."""
    from vanderer_jax import policy

    poses, towns = _check(pcfg, context_poses, town_index)
    latents = _render_encode(env, vae_cfg)
    fn = lambda pv, pp, t, ps: policy.encode_context(pp, pcfg, latents(pv, t, ps))  # noqa: E731
    return _chunked(fn, (vae_params, policy_params), (towns, poses), len(poses), chunk, progress)
