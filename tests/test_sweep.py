"""Resumable sweeps: a finished run is skipped, a stale one (other weights, call count or a config
field its strategy reads) is rerun, `force` reruns everything."""

from __future__ import annotations

import json
import os

from vanderer_jax import sweep
from vanderer_jax.config import get_preset

CFG = get_preset("tiny")


def _counting(monkeypatch):
    calls = []
    real = sweep.run_batch

    def counted(*a, **k):
        calls.append(1)
        return real(*a, **k)

    monkeypatch.setattr(sweep, "run_batch", counted)
    return calls


def test_finished_runs_are_skipped_and_stale_ones_rerun(tmp_path, monkeypatch):
    calls = _counting(monkeypatch)
    spec = sweep.RunSpec("random", "town01", 0)
    out = str(tmp_path)
    path = sweep.result_path(out, spec)
    kw = dict(random_init=True, progress=False)
    first = sweep.run_sweep([spec], CFG, out, 2, **kw)
    assert len(calls) == 1 and os.path.exists(path) and first[0]["weights"] == "random-init"
    import numpy as np  # the decisions beside the JSON: per call, candidates' ends, scores, executed plan

    dec = np.load(sweep.decisions_path(out, spec))
    assert dec["cand_end"].shape == (2, CFG.guidance.num_candidates, 2) and dec["cand_end"].dtype == np.float16
    assert dec["executed"].shape == (2, CFG.policy.horizon, 2) and dec["guided"].shape == (2,)

    again = sweep.run_sweep([spec], CFG, out, 2, **kw)
    assert len(calls) == 1, "a finished, current run must be skipped"
    assert again[0]["date"] == first[0]["date"]

    saved = json.load(open(path))
    json.dump({**saved, "weights": {"policy": "0123456789abcdef"}}, open(path, "w"))
    sweep.run_sweep([spec], CFG, out, 2, **kw)
    assert len(calls) == 2, "a run made with other weights must be rerun"
    assert json.load(open(path))["weights"] == "random-init"

    sweep.run_sweep([spec], CFG, out, 3, **kw)
    assert len(calls) == 3, "a run of another call count must be rerun"
    sweep.run_sweep([spec], CFG, out, 3, force=True, **kw)
    assert len(calls) == 4


def _result(method, cfg, weights="w", calls=5):
    return {"method": method, "weights": weights, "policy_calls": calls, "config": sweep.config_dict(cfg)}


def test_stale_reason_reads_the_fields_that_matter():
    cfg = CFG.replace(guidance={"strategy": "vanderer"})
    cur = sweep.config_dict(cfg)
    assert sweep.stale_reason(_result("vanderer", cfg), cur, "w", 5) is None
    assert "weights" in sweep.stale_reason(_result("vanderer", cfg), cur, "v", 5)
    assert "policy_calls" in sweep.stale_reason(_result("vanderer", cfg), cur, "w", 6)

    other_cost = sweep.config_dict(cfg.replace(guidance={"cost": "paper"}))
    assert "guidance.cost" in sweep.stale_reason(_result("vanderer", cfg), other_cost, "w", 5)
    # strategies that score no visual novelty ignore the VCM fields ...
    nomad = CFG.replace(guidance={"strategy": "nomad"})
    assert sweep.stale_reason(_result("nomad", nomad), sweep.config_dict(nomad.replace(guidance={"cost": "paper"})),
                              "w", 5) is None
    # ... but not the rest
    moved = sweep.config_dict(nomad.replace(guidance={"num_candidates": nomad.guidance.num_candidates + 1}))
    assert "guidance.num_candidates" in sweep.stale_reason(_result("nomad", nomad), moved, "w", 5)
    # an option the stored config lacks (added later, at its default) does not make a run stale
    old = _result("vanderer", cfg)
    del old["config"]["guidance"]["cost"]
    assert sweep.stale_reason(old, cur, "w", 5) is None


def test_stale_reason_ignores_execution_only_fields():
    """world_model.unroll changes how the rollout is computed, not its values: no rerun."""
    cfg = CFG.replace(guidance={"strategy": "vanderer"})
    unrolled = sweep.config_dict(cfg.replace(world_model={"unroll": not cfg.world_model.unroll}))
    assert sweep.stale_reason(_result("vanderer", cfg), unrolled, "w", 5) is None
    # while a world-model field that changes the predictions does rerun it
    steps = sweep.config_dict(cfg.replace(world_model={"sample_steps": cfg.world_model.sample_steps + 1}))
    assert "world_model.sample_steps" in sweep.stale_reason(_result("vanderer", cfg), steps, "w", 5)


def test_stale_reason_ignores_fields_of_other_strategies():
    """grad_steps is read by gradient guidance only: changing it reruns `grad`, not `vanderer`."""
    van = CFG.replace(guidance={"strategy": "vanderer"})
    grad = CFG.replace(guidance={"strategy": "grad"})
    more = {"grad_steps": CFG.guidance.grad_steps + 3}
    assert sweep.stale_reason(_result("vanderer", van), sweep.config_dict(van.replace(guidance=more)), "w", 5) is None
    assert "guidance.grad_steps" in sweep.stale_reason(
        _result("grad", grad), sweep.config_dict(grad.replace(guidance=more)), "w", 5)
    # a field every strategy reads still counts
    assert "guidance.top_r" in sweep.stale_reason(
        _result("vanderer", van), sweep.config_dict(van.replace(guidance={"top_r": 1})), "w", 5)
