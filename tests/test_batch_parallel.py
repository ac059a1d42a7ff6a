"""Bulk host-side encoding split over the local devices (`distributed.batch_parallel`): the VAE
latents of a data set, a policy's context encodings and the perturbed views' encodings are the
same on two (forced CPU) devices as on one, padding included.

The two-device half runs in a subprocess: XLA_FLAGS must be set before jax is imported.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from vanderer_jax import distributed

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

SCRIPT = textwrap.dedent("""
    import sys
    import jax
    import numpy as np
    from vanderer_jax import distributed, policy
    from vanderer_jax.config import get_preset
    from vanderer_jax.data import dataset as ds
    from vanderer_jax.nets import vae as vae_net
    from vanderer_jax.train import trainers as tr

    n_dev = jax.device_count()
    cfg = get_preset("tiny")
    vae = vae_net.init_vae(jax.random.PRNGKey(0), cfg.vae)
    frames = np.random.default_rng(0).integers(0, 255, (11, 32, 32, 3), dtype=np.uint8)
    lat = ds.encode_latents(vae, cfg.vae, frames, chunk=3)  # 11 frames, chunks of 3 -> 4 on 2 devices
    pol = policy.init_policy(jax.random.PRNGKey(1), cfg.policy, cfg.vae.latent_shape)
    idx = np.arange(cfg.policy.context_frames - 1, 11, dtype=np.int32)
    feat = tr.context_features("policy", cfg.policy, pol, lat, idx, chunk=5)
    _, used = distributed.batch_parallel(lambda x: x, 0, 1)
    np.savez(sys.argv[1], lat=lat, feat=feat, used=used, n_dev=n_dev)
""")


def _run(n_devices: int, out: str) -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
               XLA_FLAGS=f"--xla_force_host_platform_device_count={n_devices}")
    r = subprocess.run([sys.executable, "-c", SCRIPT, out], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    with np.load(out) as z:
        return {k: z[k] for k in z.files}


def test_encodings_on_two_devices_equal_one(tmp_path):
    one, two = _run(1, str(tmp_path / "one.npz")), _run(2, str(tmp_path / "two.npz"))
    assert int(one["used"]) == 1 and int(two["used"]) == 2 and int(two["n_dev"]) == 2
    np.testing.assert_allclose(two["lat"], one["lat"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(two["feat"], one["feat"], rtol=1e-5, atol=1e-6)
    assert np.abs(one["feat"]).sum() > 0


def test_batch_parallel_replicates_params_and_splits_the_batch():
    call, n = distributed.batch_parallel(lambda w, x: x @ w["m"] + w["b"], 1, 1)
    w = {"m": jax.numpy.ones((3, 2)), "b": np.float32(1.0)}  # a committed array and a host scalar
    x = np.arange(4 * n * 3, dtype=np.float32).reshape(4 * n, 3)
    np.testing.assert_allclose(np.asarray(call(w, x)), x @ np.ones((3, 2)) + 1.0)
    with pytest.raises(TypeError, match="expected 2 arguments"):
        call(w)
