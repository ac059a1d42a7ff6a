"""The strategy registry: every consumer reads it, and what it declares is what the code does."""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import guidance, pretrained, strategies, sweep
from vanderer_jax.guidance import baselines
from vanderer_jax.config import GuidanceConfig, get_preset


def test_every_registered_strategy_is_a_valid_config_and_aliases_resolve():
    for name in strategies.NAMES:
        assert GuidanceConfig(strategy=name).strategy == name
    assert strategies.get("nomad_star").name == "random" and strategies.get("dp_rnd").name == "rnd"
    with pytest.raises(ValueError, match="unknown strategy 'vandrer'.*vanderer"):
        strategies.get("vandrer")
    with pytest.raises(ValueError, match="GuidanceConfig.strategy"):
        GuidanceConfig(strategy="nomad_star")  # aliases are for the command line only


def test_declarations_are_checked():
    with pytest.raises(ValueError, match="unknown nets"):
        strategies.Strategy("x", "X", "x", ("policy", "vae"), vcm=False)
    fields = {f.name for f in dataclasses.fields(GuidanceConfig)}
    for s in strategies.REGISTRY.values():
        assert set(s.own_fields) <= fields, s.name


def test_loaded_nets_are_the_declared_ones():
    """random_params builds exactly the nets a strategy declares (the VAE always): a strategy that
    declares no world model gets none, so its step cannot silently read one."""
    cfg = get_preset("tiny")
    for name in ("random", "no_dp", "nomad", "rnd", "vanderer"):
        s = strategies.REGISTRY[name]
        p = pretrained.param_templates(cfg.replace(guidance={"strategy": name}), name)
        for net in strategies.NETS:
            assert (getattr(p, net) is not None) == (net in s.nets), (name, net)
        assert (p.rnd_target is not None) == ("rnd" in s.random_nets), name
    jax.clear_caches()


def test_runs_go_stale_only_on_fields_their_strategy_reads():
    cfg = get_preset("tiny")
    base = dataclasses.asdict(cfg)
    for field, value in (("grad_steps", 99), ("cost", "aligned_l2")):
        changed = dataclasses.asdict(cfg.replace(guidance={field: value}))
        for name, s in strategies.REGISTRY.items():
            res = {"weights": None, "policy_calls": 5, "distance_budget_m": None, "method": name,
                   "config": base}
            stale = sweep.stale_reason(res, changed, None, 5) is not None
            reads = (field in s.own_fields) if field in sweep.STRATEGY_ONLY_FIELDS else s.vcm
            assert stale == reads, (field, name)


def test_a_step_composed_from_the_blocks_runs_and_chooses_by_its_score():
    """docs/methods.md's "Adding a strategy" example: best-of-N with a scorer of one line executes the
    candidate with the farthest end point, and every registered step resolves."""
    def end_distance(params, cfg, prep, memory, env=None, env_state=None, cost=None):
        return (lambda waypoints, key: jnp.linalg.norm(waypoints[:, -1], axis=-1)), memory

    farthest = jax.jit(functools.partial(baselines.best_of_n, scorer=end_distance), static_argnums=1)
    cfg = get_preset("tiny").replace(guidance={"strategy": "greedy"})
    params = pretrained.random_params(cfg, jax.random.key(0), "greedy")
    memory = guidance.init_memory(params, cfg)
    s = cfg.vae.image_size
    frame = jax.random.randint(jax.random.key(1), (s, s, 3), 0, 256).astype(jnp.uint8)
    wp, memory, info = farthest(params, cfg, frame, memory, jax.random.key(2))
    dist = np.linalg.norm(np.asarray(info.candidates)[:, -1], axis=-1)
    assert int(info.chosen) == int(np.argmax(dist)) and np.ptp(dist) > 0
    np.testing.assert_array_equal(np.asarray(wp), np.asarray(info.candidates)[int(info.chosen)])
    assert int(memory.calls) == 1 and bool(memory.valid[0])  # the blocks inserted the current view
    for name in strategies.NAMES:
        assert callable(guidance.step_function(name))


def test_each_strategy_holds_only_its_own_memory():
    """`init_memory` is the registry's: the shared fields for all, `Memory.own` only where a
    strategy keeps state of its own (DP-RND's predictor, the geometric oracle's positions), and
    NoMaD's raw-frame cache only where its policy reads frames."""
    from vanderer_jax.guidance import scores

    cfg0 = get_preset("tiny")
    latent = (cfg0.policy.context_frames, *cfg0.vae.latent_shape)
    frames = (cfg0.nomad.context_frames, cfg0.nomad.image_size, cfg0.nomad.image_size, 3)
    for name in strategies.NAMES:
        cfg = cfg0.replace(guidance={"strategy": name})
        mem = jax.eval_shape(lambda p, cfg=cfg: guidance.init_memory(p, cfg), pretrained.param_templates(cfg, name))
        own = {"rnd": baselines.RNDState, "oracle_novelty": scores.Visited}.get(name)
        assert (mem.own is None) if own is None else isinstance(mem.own, own), name
        shapes = jax.tree.map(lambda x: tuple(x.shape), mem.context)
        want = {"nomad": frames, "vanderer_nomad": (frames, latent)}.get(name, latent)
        assert shapes == want, (name, shapes)
        assert mem.database.shape == (cfg.guidance.db_capacity, *cfg.vae.latent_shape)
    with pytest.raises(ValueError, match="init_memory must be 'module:function'"):
        strategies.Strategy("x", "x", "x", ("policy",), vcm=False, step="m:f", init_memory="nowhere")
