"""Checkpoint IO: msgpack + JSON manifest round trip, and clear errors for missing / mismatched files."""

import dataclasses
import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import weights as W
from vanderer_jax.config import PolicyConfig, get_preset
from vanderer_jax.policy import PolicyParams
from vanderer_jax.train.checkpoint import load_params, manifest_path, save_params

CFG = get_preset("tiny").policy


def _params(seed=0, width=4):
    k = jax.random.split(jax.random.key(seed), 3)
    return PolicyParams(
        context={"params": {"dense": {"kernel": jax.random.normal(k[0], (3, width)), "bias": jnp.zeros((width,))}}},
        unet={"params": {"conv": {"kernel": jax.random.normal(k[1], (3, 2, 5))},
                         "emb": jax.random.normal(k[2], (7,)).astype(jnp.bfloat16)}},
    )


def _equal(a, b):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb
    for x, y in zip(la, lb):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x, np.float32), np.asarray(y, np.float32))


def test_round_trip_with_manifest(tmp_path):
    p = _params()
    path = save_params(tmp_path / "policy.msgpack", p, {"config": CFG, "steps": 12, "note": "test"})
    assert path.exists() and manifest_path(path) == tmp_path / "policy.json"
    man = json.loads(manifest_path(path).read_text())
    assert man["config"]["width"] == CFG.width and man["config"]["down_dims"] == list(CFG.down_dims)
    assert man["steps"] == 12 and len(man["sha256"]) == 64 and man["param_count"] == 12 + 4 + 30 + 7
    assert man["tree"]["unet/params/emb"] == [[7], "bfloat16"]
    # restore into a real template and into an abstract one (eval_shape)
    got, m2 = load_params(path, _params(seed=1), expected_config=CFG)
    _equal(got, p)
    assert isinstance(got, PolicyParams) and m2["steps"] == 12
    got2, _ = load_params(path, jax.eval_shape(lambda: _params(seed=2)))
    _equal(got2, p)
    # no temporary files left behind
    assert sorted(x.name for x in tmp_path.iterdir()) == ["policy.json", "policy.msgpack"]


def test_missing_file_error_names_file_and_config(tmp_path):
    path = tmp_path / "nope.msgpack"
    with pytest.raises(FileNotFoundError) as e:
        load_params(path, _params(), expected_config=CFG)
    assert str(path) in str(e.value) and "PolicyConfig" in str(e.value) and '"width": 32' in str(e.value)


def test_mismatched_shapes_raise_value_error(tmp_path):
    path = save_params(tmp_path / "p.msgpack", _params(width=4), {"config": CFG})
    with pytest.raises(ValueError) as e:
        load_params(path, _params(width=6), expected_config=CFG)
    msg = str(e.value)
    assert str(path) in msg and "context/params/dense/kernel" in msg and "(3, 4)" in msg and "(3, 6)" in msg
    assert "PolicyConfig" in msg
    # a different tree (missing / extra entries)
    other = _params()._replace(unet={"params": {"other": jnp.zeros((2,))}})
    with pytest.raises(ValueError, match="missing unet/params/other"):
        load_params(path, other)


def test_config_mismatch_and_corruption(tmp_path):
    path = save_params(tmp_path / "p.msgpack", _params(), {"config": CFG})
    other = dataclasses.replace(CFG, width=64)
    with pytest.raises(ValueError) as e:
        load_params(path, _params(), expected_config=other)
    assert str(path) in str(e.value) and "width: file has 32, expected 64" in str(e.value)
    # a field added to the config after the file was written is fine at its default value
    man = json.loads(manifest_path(path).read_text())
    del man["config"]["mlp_ratio"]
    manifest_path(path).write_text(json.dumps(man))
    load_params(path, _params(), expected_config=CFG)
    with pytest.raises(ValueError, match="mlp_ratio"):
        load_params(path, _params(), expected_config=dataclasses.replace(CFG, mlp_ratio=2.0))
    # corrupted bytes
    data = bytearray(path.read_bytes())
    data[-1] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(ValueError, match="sha256"):
        load_params(path, _params())


def test_inference_only_fields_may_differ(tmp_path):
    from vanderer_jax.config import WorldModelConfig
    cfg = WorldModelConfig(width=32, depth=1, heads=2, sample_steps=3)
    path = save_params(tmp_path / "wm.msgpack", _params(), {"config": cfg})
    load_params(path, _params(), expected_config=dataclasses.replace(cfg, sample_steps=1))  # sampling only
    with pytest.raises(ValueError, match="prediction_type"):
        load_params(path, _params(), expected_config=dataclasses.replace(cfg, prediction_type="epsilon"))


def test_load_weights_per_town_fallback(tmp_path):
    base, town = _params(0), _params(3)
    save_params(tmp_path / "policy.msgpack", base, {"config": CFG})
    save_params(tmp_path / "policy_town02.msgpack", town, {"config": CFG})
    got, _ = W.load_weights("policy", _params(), town="town02", expected_config=CFG, weights_dir=tmp_path)
    _equal(got, town)
    got, _ = W.load_weights("policy", _params(), town="town05", expected_config=CFG, weights_dir=tmp_path)
    _equal(got, base)  # no per-town file: the base one
    with pytest.raises(FileNotFoundError) as e:
        W.load_weights("world_model", _params(), town="town01", expected_config=PolicyConfig(), weights_dir=tmp_path)
    msg = str(e.value)
    assert "world_model_town01.msgpack" in msg and "world_model.msgpack" in msg and "PolicyConfig" in msg
    assert W.WEIGHTS_DIR.name == "weights"
    assert W.available(tmp_path) == ["policy", "policy_town02"]


def test_interpolate_weights_mixes_base_and_finetune(tmp_path):
    """scripts/interpolate_weights.py: alpha 0 is the base, 1 the fine-tune, 0.25 a quarter of the
    way (float16 storage), the manifest names both files; mismatched trees and alpha outside
    [0, 1] are refused."""
    import sys

    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "scripts"))
    try:
        import interpolate_weights as IW
    finally:
        sys.path.pop(0)
    from vanderer_jax import pretrained
    from vanderer_jax.train import trainers as tr

    tiny = get_preset("tiny")
    base = tr.cast_floats(pretrained.random_params(tiny, jax.random.key(0), "random").policy, "float32")
    ft = jax.tree_util.tree_map(lambda x: x + 1.0, base)
    bdir, fdir, odir = tmp_path / "b", tmp_path / "f", tmp_path / "o"
    save_params(bdir / "policy.msgpack", tr.params_as_stored(base, "float16"), {"config": tiny.policy})
    save_params(fdir / "policy_town01.msgpack", tr.params_as_stored(ft, "float16"), {"config": tiny.policy})
    for alpha in (0.0, 0.25, 1.0):
        assert IW.main(["--preset", "tiny", "--town", "town01", "--base-dir", str(bdir), "--finetune-dir",
                        str(fdir), "--alpha", str(alpha), "--out-dir", str(odir)]) == 0
        got, man = W.load_weights("policy", base, town="town01", expected_config=tiny.policy, weights_dir=odir)
        want = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float16).astype(np.float32) + alpha, base)
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            np.testing.assert_allclose(np.asarray(g, np.float32), w, rtol=2e-3, atol=2e-3)
        assert man["interpolation"]["alpha"] == alpha
        assert man["interpolation"]["finetune_sha256"] != man["interpolation"]["base_sha256"]
    # two fine-tunes of one town: the base is the town's file in --base-dir, never its base net
    save_params(bdir / "policy_town01.msgpack", tr.params_as_stored(ft, "float16"), {"config": tiny.policy})
    assert IW.main(["--preset", "tiny", "--town", "town01", "--base-dir", str(bdir), "--base-is-finetune",
                    "--finetune-dir", str(fdir), "--alpha", "0.5", "--out-dir", str(odir)]) == 0
    got, man = W.load_weights("policy", base, town="town01", expected_config=tiny.policy, weights_dir=odir)
    want = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float16).astype(np.float32) + 1.0, base)
    for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(np.asarray(g, np.float32), w, rtol=2e-3, atol=2e-3)
    with pytest.raises(SystemExit):  # no town02 fine-tune in bdir: refused, not the base net
        IW.main(["--preset", "tiny", "--town", "town02", "--base-dir", str(bdir), "--base-is-finetune",
                 "--finetune-dir", str(fdir), "--alpha", "0.5", "--out-dir", str(odir)])
    with pytest.raises(SystemExit):
        IW.main(["--town", "town01", "--finetune-dir", str(fdir), "--alpha", "1.5", "--out-dir", str(odir)])
    with pytest.raises(ValueError, match="different trees"):
        IW.interpolate(base, {"other": np.zeros(3)}, 0.5)
