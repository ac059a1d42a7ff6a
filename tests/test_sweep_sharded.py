"""Sharded sweeps (issue #9): the batch of environments sharded over 4 (forced CPU) devices gives
the same runs as one device, padding included (3 seeds on 4 devices).

Each configuration runs in its own subprocess (XLA_FLAGS must be set before jax is imported);
the two run side by side, so the test costs about one compile (~25-35 s on the 2-core VM).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SEEDS = (0, 1, 2)  # 3 runs on 4 devices: one padded slot
CALLS = 3

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax
    import numpy as np
    from vanderer_jax import distributed, pretrained, sweep
    from vanderer_jax.config import get_preset

    n_dev, out_dir, calls = int(sys.argv[1]), sys.argv[2], int(sys.argv[3])
    seeds = [int(s) for s in sys.argv[4].split(",")]
    assert jax.device_count() == 4, jax.devices()
    # the literal DDPM sampler: over random nets DDIM's first step (the net's error x 204 before
    # clipping) turns the sharded program's float re-association into other plans; this test is
    # about sharding, not the sampler
    cfg = get_preset("tiny").replace(policy={"sampler": "ddpm"})
    specs = [sweep.RunSpec("random", "town01", s) for s in seeds]
    res = sweep.run_sweep(specs, cfg, out_dir, calls, random_init=True, progress=False,
                          devices=n_dev)
    info = {"sharded_over": [r["sharded_over"] for r in res],
            "devices": [r["devices"] for r in res], "padded": [r["batch_padded"] for r in res]}
    if n_dev > 1:
        # the placed inputs and the outputs of one batch really span the mesh
        mesh = distributed.make_mesh(n_dev)
        x = distributed.put_global(np.arange(distributed.padded_size(len(seeds), mesh)),
                                   distributed.batch_sharding(mesh))
        info["input_devices"] = len(x.sharding.device_set)
        info["input_shards"] = len(x.addressable_shards)
    json.dump(info, open(out_dir + "/info.json", "w"))
""")


def _launch(n_dev: int, out_dir: str) -> subprocess.Popen:
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4",
               JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.pop("VANDERER_DISTRIBUTED", None)
    return subprocess.Popen([sys.executable, "-c", SCRIPT, str(n_dev), out_dir, str(CALLS),
                             ",".join(map(str, SEEDS))], env=env, cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _load(out_dir: str):
    runs = {}
    for s in SEEDS:
        with open(os.path.join(out_dir, f"random_town01_s{s}.json")) as f:
            runs[s] = json.load(f)
    with open(os.path.join(out_dir, "info.json")) as f:
        return runs, json.load(f)


def test_sharded_sweep_matches_one_device(tmp_path):
    d4, d1 = str(tmp_path / "dev4"), str(tmp_path / "dev1")
    os.makedirs(d4)
    os.makedirs(d1)
    procs = {4: _launch(4, d4), 1: _launch(1, d1)}
    for n, p in procs.items():
        out, _ = p.communicate(timeout=600)
        assert p.returncode == 0, f"{n}-device sweep failed:\n{out[-4000:]}"
    r4, info4 = _load(d4)
    r1, info1 = _load(d1)

    assert info4["devices"] == [4] * len(SEEDS) and info4["sharded_over"] == [4] * len(SEEDS)
    assert info4["padded"] == [4] * len(SEEDS)
    assert info4["input_devices"] == 4 and info4["input_shards"] == 4
    assert info1["devices"] == [1] * len(SEEDS) and info1["sharded_over"] == [1] * len(SEEDS)

    for s in SEEDS:
        a, b = r4[s], r1[s]
        assert a["run_id"] == b["run_id"] == f"random_town01_s{s}"
        assert a["policy_calls"] == b["policy_calls"] == CALLS
        for k in ("area_m2", "path_length_m", "apl_m", "collisions", "policy_calls"):
            # float noise only: per-device batch shapes differ (1 vs 3), so XLA's CPU code does too
            np.testing.assert_allclose(a["metrics"][k], b["metrics"][k], rtol=1e-4, atol=1e-3,
                                       err_msg=f"seed {s} {k}: {a['metrics']} vs {b['metrics']}")
        ta, tb = a["trace"], b["trace"]
        np.testing.assert_allclose(ta["area_m2"], tb["area_m2"], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(ta["path_length_m"], tb["path_length_m"], rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(ta["start_pose"], tb["start_pose"], rtol=1e-6, atol=1e-5)
        pa, pb = np.asarray(ta["positions"]), np.asarray(tb["positions"])
        assert pa.shape == pb.shape == (CALLS * 20, 2)
        np.testing.assert_allclose(pa, pb, atol=0.02)  # positions are stored rounded to 1 cm
        np.testing.assert_allclose(pa[-1], pb[-1], atol=0.02)  # final pose
    # different seeds start from different poses (the padded slot did not leak into a real run)
    assert len({tuple(r4[s]["trace"]["start_pose"]) for s in SEEDS}) == len(SEEDS)
