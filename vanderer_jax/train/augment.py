"""Training windows at states the expert never drives, rendered at perturbed poses.

`data.recovery.perturbed_windows` picks open-road windows of the collected drives and turns and
shifts the car off its lane (up to the right curb), with recovery labels from there. This renders
their context views with the env's own renderer (`VandererEnv.render_pose`: the views a car at
those poses would see), encodes them with the VAE and the policy's (frozen) context encoder, and
returns what `trainers.train_policy_net(..., freeze_context=True, extra_train=...)` trains on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def perturbed_features(env, vae_params, vae_cfg, policy_params, pcfg, town_index, context_poses,
                       chunk: int = 32, progress: bool = False) -> np.ndarray:
    """(n, D) float32: the context encodings of windows whose views are rendered at
    `context_poses` (n, C, 3) world poses (oldest first) in the env's towns `town_index` (n,)."""
    from vanderer_jax import policy
    from vanderer_jax.nets import vae as vae_net

    poses = np.asarray(context_poses, np.float32)
    towns = np.asarray(town_index, np.int32)
    if poses.ndim != 3 or poses.shape[1] != pcfg.context_frames or poses.shape[2] != 3:
        raise ValueError(f"context_poses must be (n, {pcfg.context_frames}, 3), got {poses.shape}")
    if towns.shape != poses.shape[:1]:
        raise ValueError(f"town_index must be ({poses.shape[0]},), got {towns.shape}")

    @jax.jit
    def encode(p_vae, p_pol, t, ps):  # (B,), (B, C, 3) -> (B, D)
        frames = jax.vmap(lambda ti, pc: jax.vmap(lambda q: env.render_pose(ti, q))(pc))(t, ps)
        b, c = frames.shape[:2]
        lat = vae_net.vae_encode(p_vae, vae_cfg, frames.reshape(b * c, *frames.shape[2:]))
        return policy.encode_context(p_pol, pcfg, lat.reshape(b, c, *lat.shape[1:]))

    n = len(poses)
    out = None
    it = range(0, n, chunk)
    if progress:
        from tqdm.auto import tqdm

        it = tqdm(it, desc="perturbed windows", unit="chunk")
    for a in it:
        i = np.resize(np.arange(a, min(a + chunk, n)), chunk)  # one compiled shape
        enc = np.asarray(encode(vae_params, policy_params, jnp.asarray(towns[i]), jnp.asarray(poses[i])))
        m = min(chunk, n - a)
        if out is None:
            out = np.zeros((n, enc.shape[-1]), np.float32)
        out[a:a + m] = enc[:m]
    return out if out is not None else np.zeros((0, 0), np.float32)

