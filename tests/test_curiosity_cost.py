"""The curiosity cost study (experiments/curiosity_cost_study.py): its statistics, a regression
test of the default VCM cost on the shipped VAE, and an end-to-end smoke run (tiny, random init)."""

import json
import math
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "experiments"))

import curiosity_cost_study as ccs  # noqa: E402
from vanderer_jax.config import COSTS, GuidanceConfig, cost_spec  # noqa: E402


def test_roc_auc_and_spearman_match_direct_definitions():
    rng = np.random.default_rng(0)
    neg = np.round(rng.normal(0.0, 1.0, 37), 1)  # rounded: ties between and within classes
    pos = np.round(rng.normal(0.8, 1.0, 23), 1)
    direct = np.mean([(p > n) + 0.5 * (p == n) for p in pos for n in neg])
    assert ccs.roc_auc(neg, pos) == pytest.approx(direct, abs=1e-12)
    assert ccs.roc_auc(neg, neg + 100.0) == 1.0 and ccs.roc_auc(neg + 100.0, neg) == 0.0
    assert math.isnan(ccs.roc_auc([], pos))

    a = np.round(rng.normal(size=50), 1)
    b = a + rng.normal(0.0, 0.7, 50)
    ra, rb = ccs.rankdata(a), ccs.rankdata(b)
    # average ranks: the ranks of equal values are equal and the rank sum is n(n+1)/2
    assert ra.sum() == pytest.approx(50 * 51 / 2)
    for v in np.unique(a):
        assert np.ptp(ra[a == v]) == 0
    ca, cb = ra - ra.mean(), rb - rb.mean()
    assert ccs.spearman(a, b) == pytest.approx(np.sum(ca * cb) / np.sqrt(np.sum(ca ** 2) * np.sum(cb ** 2)))
    assert ccs.spearman(a, a ** 3 + 5) == pytest.approx(1.0)
    assert math.isnan(ccs.spearman(np.ones(5), np.arange(5)))


def test_probe_geometry_of_each_category():
    from vanderer_jax.env.towns import get_town

    town = get_town("town02")
    route = ccs.route_for_town(town, 95.0, seed=0)
    db = ccs.database_poses(route, 5.0)
    assert len(db) == 20 and route["s"][-1] == pytest.approx(95.0, abs=0.6)
    pr = ccs.make_probes(town, route, db, 6, np.random.default_rng(0))
    cat, dist = pr["category"], pr["dist"]
    assert np.all(dist[cat == "revisit"] <= 2.5 + 2.0 + 1e-6)  # <= half the DB spacing + 2 m jitter
    assert np.all((dist[cat == "other_lane"] > 2.0) & (dist[cat == "other_lane"] < 6.5))
    assert np.all(dist[cat == "other_streets"] >= 10.0)
    if np.any(cat == "cross_street"):
        assert np.all(dist[cat == "cross_street"] > 6.0)
    # the opposite probes face the other way from the route
    ctx = ccs.context_poses(pr["poses"], 1, 5.0)
    assert ctx.shape == (len(cat), 4, 3)
    np.testing.assert_allclose(np.linalg.norm(ctx[:, -1, :2] - pr["poses"][:, :2], axis=-1), 5.0, atol=1e-6)


# Measured on the shipped cpu-preset VAE (2026-12-12, session 3): default
# 'unmatched_far+neighbourhood' AUC 0.92, literal 'paper' 0.39; the per-patch 'match_fraction'
# default of sessions 1-2 had 0.76. The floor is the target.
AUC_TARGET = 0.9


def _shipped_vae_revisit_auc():
    wdir = os.environ.get("VANDERER_TEST_WEIGHTS")  # default: the shipped vanderer_jax/weights
    if not ccs.weights_available(["vae"], wdir):
        pytest.skip("the shipped VAE weights (vanderer_jax/weights/vae.msgpack) do not exist yet")
    from vanderer_jax.env.towns import get_town

    cfg = ccs.build_config("cpu")
    nets, cfg, _ = ccs.load_nets(cfg, ["vae"], weights_dir=wdir)
    town = get_town("town02")
    route = ccs.route_for_town(town, 95.0, seed=0)
    db = ccs.database_poses(route, 5.0)  # 20 database frames
    pr = ccs.make_probes(town, route, db, 10, np.random.default_rng(0), categories=("revisit", "other_streets"),
                         dist_bins=(ccs.FAR_M + 5.0, 100.0, 200.0))
    renderer = ccs.Renderer(["town02"], cfg.env)
    db_lat = ccs.encode(nets["vae"], cfg, renderer("town02", db))
    pr_lat = ccs.encode(nets["vae"], cfg, renderer("town02", pr["poses"]))
    default = cost_spec(GuidanceConfig())  # a study row spec, e.g. "unmatched_far+neighbourhood"
    scores = ccs.novelty_scores(pr_lat, db_lat, cfg, costs=tuple(dict.fromkeys((default, "paper"))))
    m = {c: ccs.probe_metrics(v, pr["dist"], pr["category"]) for c, v in scores.items()}
    print(f"town02, shipped VAE: AUC revisit vs > {ccs.FAR_M:g} m: default {default!r} "
          f"{m[default]['auc_revisit_vs_far']:.3f} (rho {m[default]['spearman_rho']:.2f}); "
          f"literal 'paper' {m['paper']['auc_revisit_vs_far']:.3f} (rho {m['paper']['spearman_rho']:.2f})")
    assert m[default]["n_revisit"] == 10 and m[default]["n_far"] == 10
    return m[default]["auc_revisit_vs_far"]


def test_shipped_vae_default_cost_separates_revisits_from_far_places():
    """Regression (issue #10's target): on the shipped VAE's latents of rendered town02 frames,
    the default cost and descriptor tell same-heading revisits from places > 50 m away with
    ROC-AUC >= 0.9."""
    assert _shipped_vae_revisit_auc() >= AUC_TARGET


def test_study_runs_end_to_end_tiny_random_init(tmp_path):
    res = ccs.main(["--preset", "tiny", "--random-init", "--towns", "town02", "--route-m", "40",
                    "--probes-per-category", "3", "--timing-repeats", "1", "--out-dir", str(tmp_path), "--quiet"])
    for p in [res["paths"]["markdown"], res["paths"]["json"], *res["plots"]]:
        assert os.path.getsize(p) > 0
    assert len(res["plots"]) == len(COSTS)
    assert res["recommended_default"] in COSTS
    saved = json.load(open(res["paths"]["json"]))
    assert saved["recommended_default"] == res["recommended_default"]
    t = res["towns_info"]["town02"]
    assert t["db_frames"] == 9 and t["counts"]["revisit"] == 3
    for src in ("vae", "wm"):
        for c in COSTS:
            nov = res["probes"]["town02"]["novelty"][src][c]
            assert np.all(np.isfinite(nov)), (src, c)
            m = res["pooled"][src][c]
            assert np.isfinite(m["auc_revisit_vs_far"]) and m["n_far"] > 0
            assert np.isfinite(res["timing"]["cpu"]["us_per_pair"][c]) and res["timing"]["cpu"]["us_per_pair"][c] > 0
    assert any(np.isfinite(res["pooled"]["vae"][c]["spearman_rho"]) for c in COSTS)
    assert "Recommended default cost" in open(res["paths"]["markdown"]).read()


def test_cost_specs_name_a_cost_and_a_descriptor():
    assert ccs.split_spec("paper") == ("paper", "patch")
    assert ccs.split_spec("unmatched_far+neighbourhood") == ("unmatched_far", "neighbourhood")
    assert ccs.parse_costs("paper, unmatched_far+position") == ("paper", "unmatched_far+position")
    for bad in ("cheap", "paper+sift", ""):
        with pytest.raises(ValueError):
            ccs.parse_costs(bad)
    rng = np.random.default_rng(0)
    q, db = rng.normal(size=(3, 4, 4, 4)), rng.normal(size=(5, 4, 4, 4))
    cfg = ccs.build_config("tiny")
    s = ccs.novelty_scores(q, db, cfg, ("unmatched_far", "unmatched_far+neighbourhood"))
    assert s["unmatched_far"].shape == s["unmatched_far+neighbourhood"].shape == (3,)
    assert not np.allclose(s["unmatched_far"], s["unmatched_far+neighbourhood"])
