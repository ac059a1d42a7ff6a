#!/usr/bin/env python3
"""Accept shipped weights on changed towns only after re-measuring them there.

Every weights manifest records the `town_hash` of the towns its training data came from, and
tests/test_weights.py fails when the towns change. When a change is small (e.g. the corner curbs
of issue #3) and retraining is not possible, the weights may be *revalidated* instead: rerun the
policy evidence on the current towns,

    python experiments/eval_policy.py --preset cpu --pf-calls-per-start 100

then stamp the weights whose figures pass the thresholds below:

    python scripts/revalidate_weights.py --evidence experiments/results/eval_policy/eval_policy_cpu.json \\
        --note "towns v2: corner curbs" vae policy policy_town01 ...

The stamp (`validated_town_hashes` in the manifest: hash, evidence file, git commit, figures) is
what the test accepts besides the training hash. Thresholds: VAE held-out PSNR >= 26 dB in every
town; our policy's min-of-8 final-waypoint error median <= 2 m in every town and collision
rate (PF) <= 10 % pooled; NoMaD weights: evaluated (figures recorded), no threshold, since the
shipped NoMaD is known to be undertrained.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

PSNR_MIN_DB = 26.0
MIN_FDE_MEDIAN_MAX_M = 2.0
PF_MAX_PERCENT = 10.0


def figures_for(name: str, ev: dict) -> tuple[dict, list[str]]:
    """The evidence figures for weights `name` and the list of failed thresholds."""
    fails, fig = [], {}
    if name == "vae":
        for town, r in ev["vae"]["per_town"].items():
            fig[town] = {"psnr_mean_db": r["mean"]}
            if r["mean"] < PSNR_MIN_DB:
                fails.append(f"{town} PSNR {r['mean']:.2f} < {PSNR_MIN_DB}")
        return fig, fails
    kind, _, town = name.partition("_")
    method = "ours" if kind == "policy" else "nomad" if kind == "nomad" else None
    if method is None:
        raise ValueError(f"{name}: only vae, policy[_town] and nomad[_town] weights can be revalidated "
                         "by eval_policy (retrain the world model instead)")
    towns = [town] if town else list(ev["policy"])
    for t in towns:
        r = ev["policy"][t][method]["min_fde"]
        fig[t] = {"min_fde_median_m": r["median"], "min_fde_mean_m": r["mean"]}
        if method == "ours" and r["median"] > MIN_FDE_MEDIAN_MAX_M:
            fails.append(f"{t} minFDE median {r['median']:.2f} m > {MIN_FDE_MEDIAN_MAX_M}")
    coll = (ev.get("collisions") or {}).get("random" if method == "ours" else method)  # keyed by strategy
    if not coll or any(t not in coll for t in towns):
        fails.append("no collision runs in the evidence (run eval_policy with --pf-calls-per-start > 0)")
    else:
        n = sum(coll[t]["collisions"] for t in towns)
        calls = sum(coll[t]["policy_calls"] for t in towns)
        pf = 100.0 * n / calls
        fig["pf_percent_pooled"] = pf
        fig["policy_calls"] = calls
        if method == "ours" and pf > PF_MAX_PERCENT:
            fails.append(f"PF {pf:.1f} % > {PF_MAX_PERCENT}")
    return fig, fails


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("names", nargs="+", help="weights names (files <name>.json in --weights)")
    p.add_argument("--evidence", required=True, help="eval_policy JSON measured on the current towns")
    p.add_argument("--note", required=True, help="what changed in the towns")
    p.add_argument("--weights", default=os.path.join(ROOT, "vanderer_jax", "weights"))
    args = p.parse_args(argv)

    from vanderer_jax.atomic import atomic_write_json
    from vanderer_jax.data.collect import town_hash
    from vanderer_jax.env.towns import TOWN_NAMES

    with open(args.evidence) as f:
        ev = json.load(f)
    current = town_hash(TOWN_NAMES)
    if ev.get("town_hash") != current:
        raise SystemExit(f"{args.evidence} was measured on towns {ev.get('town_hash')}, not the current {current}")
    if ev.get("weights") == "random-init":
        raise SystemExit(f"{args.evidence} evaluated random weights")
    bad = 0
    for name in args.names:
        path = os.path.join(args.weights, f"{name}.json")
        with open(path) as f:
            man = json.load(f)
        fig, fails = figures_for(name, ev)
        if fails:
            print(f"{name}: NOT revalidated: " + "; ".join(fails))
            bad += 1
            continue
        stamps = [s for s in man.get("validated_town_hashes", []) if s["town_hash"] != current]
        stamps.append({"town_hash": current, "trained_town_hash": man.get("town_hash"), "note": args.note,
                       "evidence": os.path.relpath(args.evidence, ROOT), "evidence_commit": ev.get("git_commit"),
                       "evidence_date": ev.get("date"), "figures": fig})
        man["validated_town_hashes"] = stamps
        atomic_write_json(path, man)
        print(f"{name}: revalidated on towns {current[:12]} ({fig})")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
