"""The shipped weights: they load into the cpu preset, fit its configs, match today's towns."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import pretrained
from vanderer_jax import weights as W
from vanderer_jax.config import get_preset
from vanderer_jax.data.collect import town_hash
from vanderer_jax.env.towns import TOWN_NAMES

SHIPPED = sorted(p[: -len(".msgpack")] for p in os.listdir(W.WEIGHTS_DIR) if p.endswith(".msgpack"))
CPU = get_preset("cpu")


def _manifest(name):
    with open(os.path.join(W.WEIGHTS_DIR, f"{name}.json")) as f:
        return json.load(f)


def test_weights_are_shipped_and_small():
    assert {"vae", "policy"} <= set(SHIPPED), SHIPPED
    total = sum(os.path.getsize(os.path.join(W.WEIGHTS_DIR, f"{n}.msgpack")) for n in SHIPPED)
    assert total <= 40 * 2**20, f"shipped weights take {total / 2**20:.1f} MB > 40 MB"


@pytest.mark.parametrize("name", SHIPPED)
def test_towns_unchanged_under_shipped_weights(name):
    """Weights trained on other towns would silently be wrong: the town definitions' hash must match
    the training data's, or the weights must have been re-measured on the current towns and passed
    (scripts/revalidate_weights.py stamps `validated_town_hashes` with the evidence)."""
    m = _manifest(name)
    current = town_hash(TOWN_NAMES)
    validated = [s for s in m.get("validated_town_hashes", []) if s["town_hash"] == current]
    assert m["town_hash"] == current or validated, (
        f"{name}: the towns changed since these weights were trained; retrain them "
        "(or re-measure and stamp them with scripts/revalidate_weights.py)")
    for s in validated:  # a stamp names its evidence, which must be in the repository
        assert os.path.exists(os.path.join(os.path.dirname(__file__), "..", s["evidence"])), s


def test_shipped_weights_load_with_their_configs():
    strategy = "vanderer" if "world_model" in SHIPPED else "random"
    params, cfg, manifests = pretrained.load_params(CPU, strategy, town="town01")
    assert cfg.vae.scale_factor == pytest.approx(manifests["vae"]["scale_factor"])
    assert params.policy is not None
    # the per-town fine-tune where one ships, else the base model
    assert manifests["policy"].get("town") == ("town01" if "policy_town01" in SHIPPED else None)
    if strategy == "vanderer":
        assert params.world_model is not None


def test_cpu_fast_is_the_cpu_nets_with_a_cheaper_step():
    """cpu_fast runs the shipped cpu weights: its nets' configs equal the cpu preset's, it differs
    only in inference knobs (one world-model jump, fewer DDIM steps, a smaller database over the
    same span of calls), and the weights load into it."""
    fast = get_preset("cpu_fast")
    for section in ("vae", "policy", "nomad", "env"):
        assert getattr(fast, section) == getattr(CPU, section), section
    wm_diff = {f for f in CPU.world_model.__dataclass_fields__
               if getattr(fast.world_model, f) != getattr(CPU.world_model, f)}
    assert wm_diff == {"sample_steps"} <= set(CPU.world_model.INFERENCE_ONLY)
    g, gc = fast.guidance, CPU.guidance
    assert g.rollout_stride == fast.policy.horizon  # one jump
    assert g.db_capacity * g.db_stride == gc.db_capacity * gc.db_stride  # the same span of calls
    assert g.db_capacity < gc.db_capacity
    if "world_model" in SHIPPED:
        params, cfg, _ = pretrained.load_params(fast, "vanderer", town="town01")
        assert cfg.name == "cpu_fast" and cfg.world_model.sample_steps == 2
        assert params.world_model is not None


def test_a_config_mismatch_names_the_file():
    tmpl = pretrained.random_params(get_preset("tiny"), jax.random.key(0), "random")
    with pytest.raises(ValueError, match="policy"):
        W.load_weights("policy", tmpl.policy, expected_config=get_preset("tiny").policy)


@pytest.mark.parametrize("strategy", ["vanderer", "nomad", "rnd"])
def test_param_templates_describe_random_params(strategy):
    """Loading uses shape-only templates (no init compute): they must be random_params' tree."""
    cfg = get_preset("tiny")
    real = pretrained.random_params(cfg, jax.random.key(0), strategy)
    tmpl = pretrained.param_templates(cfg, strategy)
    assert jax.tree.structure(tmpl) == jax.tree.structure(real)
    for t, r in zip(jax.tree.leaves(tmpl), jax.tree.leaves(real)):
        assert isinstance(t, jax.ShapeDtypeStruct) and (t.shape, t.dtype) == (r.shape, r.dtype)


def test_rnd_nets_of_loaded_params_are_the_fixed_random_ones():
    """DP-RND's target and initial predictor are not loaded: they must equal random_params'."""
    params, _, _ = pretrained.load_params(CPU, "rnd", town="town01")
    ref = pretrained.random_params(CPU, jax.random.key(0), "rnd")
    for a, b in zip(jax.tree.leaves((params.rnd_target, params.rnd_predictor_init)),
                    jax.tree.leaves((ref.rnd_target, ref.rnd_predictor_init))):
        assert not isinstance(a, jax.ShapeDtypeStruct)
        assert (jax.numpy.asarray(a) == b).all()


def test_random_params_host_init_path_is_the_same_and_uncommitted(monkeypatch):
    """Off the CPU, random_params inits on the host CPU and moves the nets to the default device.
    Same values, and arrays that jit treats like fresh ones: committed arrays (what
    jax.device_put(x, device) makes) compile a second time once a step's output is fed back."""
    cfg = get_preset("tiny")
    ref = pretrained.random_params(cfg, jax.random.key(0), "vanderer")
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")  # take the accelerator path, on CPU
    moved = pretrained.random_params(cfg, jax.random.key(0), "vanderer")
    assert jax.tree.structure(moved) == jax.tree.structure(ref)
    for a, b in zip(jax.tree.leaves(moved), jax.tree.leaves(ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))

    def compiles(w):
        f = jax.jit(lambda w, m: m + w.sum())
        f(w, f(w, jnp.zeros(())))
        return f._cache_size()

    w = jax.tree.leaves(moved)[0]
    assert compiles(w) == 1
    assert compiles(jax.device_put(w, jax.devices()[0])) == 2  # what the check above guards against
