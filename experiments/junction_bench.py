"""Junction decision benchmark: having seen one exit road, does the car take another?

A trial = (town, junction-approach state, the "visited" exit). With a fresh memory, the
strategy's guided step is first called on frames rendered along the visited exit's lane (from
the junction outward, every `--exit-spacing` m, heading along the lane), then at the 3 context
poses and the decision pose of the approach (`--decision-before-end` m before the approach lane
ends). Every call's env state is `env.reset_at(pose)`, so the oracles get the true pose. The
executed plan of the decision call is the decision: its final waypoint, mapped to the world with
the decision pose, is classified (`_junctions.classify_exit`); success = an exit other than the
visited one (-1, still in the junction or back the way it came, is a failure and is counted).

The trials are the same for every strategy (deterministic from --seed, round-robin over the
towns). Each finished trial is one JSON line of experiments/results/junction_bench/<label>.jsonl
(non-finite scores as JSON's Infinity/NaN, which Python's json reads); a rerun skips the trials
already there. `--report-only` writes experiments/results/junction_bench_<preset>.md and .json.

    python experiments/junction_bench.py --trials 100 --strategies random,vanderer
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import _junctions as J  # noqa: E402
from _common import write_report  # noqa: E402
from vanderer_jax import strategies  # noqa: E402

HERE = os.path.dirname(os.path.abspath(__file__))
TOWNS = ("town01", "town02", "town03", "town04", "town05")
# label -> (strategy, guidance overrides)
VARIANTS = {
    "random": ("random", {}),
    "vanderer": ("vanderer", {}),
    "oracle_novelty": ("oracle_novelty", {}),
    "oracle_wm": ("oracle_wm", {}),
    "oracle_path": ("oracle_path", {}),
    "greedy": ("greedy", {}),
    "vanderer_paper": ("vanderer", {"cost": "paper", "descriptor": "patch"}),
    "no_frm": ("no_frm", {}),
    "rnd": ("rnd", {}),
}
# table labels: the registry's, and one for the variant that is a config
NAMES = {**{k: strategies.label(k) for k in VARIANTS}, "vanderer_paper": "VANDERER (paper's cost)"}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cpu")
    p.add_argument("--strategies", default=",".join(VARIANTS), help=f"labels among {', '.join(VARIANTS)}")
    p.add_argument("--trials", type=int, default=100, help="trials per strategy (round-robin over towns)")
    p.add_argument("--towns", default=",".join(TOWNS))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--exit-calls", type=int, default=8, help="guided-step calls along the visited exit")
    p.add_argument("--exit-spacing", type=float, default=5.0, help="metres between those calls' poses")
    p.add_argument("--decision-before-end", type=float, default=3.0,
                   help="the decision pose: this far before the approach lane's end (m)")
    p.add_argument("--out-dir", default=os.path.join(HERE, "results", "junction_bench"))
    p.add_argument("--report-only", action="store_true", help="run nothing; write the tables")
    p.add_argument("--guidance", action="append", default=[], metavar="FIELD=VALUE",
                   help="GuidanceConfig override for every strategy (repeatable), e.g. cem_iters=2")
    p.add_argument("--policy", action="append", default=[], metavar="FIELD=VALUE",
                   help="PolicyConfig override (repeatable), e.g. sampler=ddpm")
    p.add_argument("--tag", default="", help="suffix of the result files (variants of one protocol)")
    p.add_argument("--weights", default=None, help="weights folder (default: the shipped ones)")
    return p.parse_args(argv)


# --------------------------------------------------------------------------------------------
# trials


def parse_overrides(items) -> dict:
    """["cem_iters=2", "min_std=0.3", "cost=paper"] -> {"cem_iters": 2, "min_std": 0.3, "cost": "paper"}."""
    out = {}
    for item in items:
        key, sep, val = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"override {item!r}: want FIELD=VALUE")
        try:
            out[key] = json.loads(val)
        except json.JSONDecodeError:
            out[key] = val
    return out


def make_trials(args) -> list[dict]:
    """Trial i: town i % T, that town's approach state i // T, a visited exit drawn per state."""
    towns_ = [t for t in args.towns.split(",") if t]
    per_town = math.ceil(args.trials / len(towns_))
    states = {t: J.approach_states(t, per_town, args.seed, before_lane_end=args.decision_before_end)
              for t in towns_}
    out = []
    for i in range(args.trials):
        town = towns_[i % len(towns_)]
        k = i // len(towns_)
        st = states[town][k]
        rng = np.random.default_rng([args.seed, TOWNS.index(town), k, 77])
        visited = int(rng.integers(len(st.exit_nodes)))
        out.append({"id": f"{town}:{k}:lane{st.lane}:exit{visited}", "index": i, "town": town,
                    "state": st, "visited": visited})
    return out


def done_ids(path: str) -> set:
    if not os.path.exists(path):
        return set()
    ids = set()
    with open(path) as f:
        for line in f:
            line = line.strip()
            if line:
                try:
                    ids.add(json.loads(line)["id"])
                except (json.JSONDecodeError, KeyError):  # a line cut by a kill: redo that trial
                    continue
    return ids


def load_rows(path: str) -> list[dict]:
    rows = {}
    if os.path.exists(path):
        with open(path) as f:
            for line in f:
                try:
                    r = json.loads(line)
                except json.JSONDecodeError:
                    continue
                rows[r["id"]] = r
    return list(rows.values())


class Runner:
    """One strategy: its cfg, its jitted step (one compile, reused over towns), per-town params."""

    def __init__(self, label, base, env, town_names):
        import jax

        from vanderer_jax import guidance

        strategy, over = VARIANTS[label]
        self.label = label
        self.cfg0 = base.replace(guidance={"strategy": strategy, **over})
        self.env = env
        self.town_names = town_names
        self.params, self.cfg, self.step = {}, None, None
        self.needs_env = guidance.needs_env(self.cfg0)
        self.reset_at = jax.jit(env.reset_at)
        from vanderer_jax.env import coverage as cov

        self.mark = jax.jit(cov.update_coverage)
        self.guidance = guidance

    def town(self, town):
        from vanderer_jax import pretrained

        if town not in self.params:
            strategy = self.cfg0.guidance.strategy
            params, cfg, _ = pretrained.load_params(self.cfg0, strategy, town=town,
                                                    weights_dir=self.args.weights)
            if self.step is None or cfg != self.cfg:
                self.cfg = cfg
                self.step = self.guidance.make_guided_step(cfg, env=self.env if self.needs_env else None)
            self.params[town] = params
        return self.params[town]

    def trial(self, tr, seed):
        st = tr["state"]
        wp, info, guided, _ = self.drive(tr, seed)
        return self.record(tr, st, wp, info, guided)

    def drive(self, tr, seed):
        """The trial's calls: the visited exit road, then the approach. Returns the decision
        call's (waypoints, info), which calls were guided, and the memory after the decision."""
        import jax

        st = tr["state"]
        params = self.town(tr["town"])
        ti = self.town_names.index(tr["town"])
        memory = self.guidance.init_memory(params, self.cfg)
        key = jax.random.fold_in(jax.random.key(seed), tr["index"])
        exit_poses = J.exit_lane_poses(st, tr["visited"], n=self.args.exit_calls,
                                       spacing=self.args.exit_spacing)
        poses = np.concatenate([exit_poses, st.poses], 0)
        guided = []
        coverage = None  # the cells the car has been in: the exit road driven, then the approach
        for c, pose in enumerate(poses):
            es = self.reset_at(pose.astype(np.float32), ti)
            if self.needs_env:  # teleported states start a fresh coverage; give them the trial's
                prev = poses[c - 1][:2] if c not in (0, len(exit_poses)) else pose[:2]
                base = es.info["coverage"] if coverage is None else coverage
                coverage = self.mark(base, prev.astype(np.float32), pose[:2].astype(np.float32))
                es = es.replace(info={**es.info, "coverage": coverage})
            wp, memory, info = self.step(params, es.obs["rgb"], memory, jax.random.fold_in(key, c),
                                         es if self.needs_env else None)
            guided.append(bool(info.guided))
        wp, info = jax.device_get((wp, info))
        return wp, info, guided, memory

    def record(self, tr, st, wp, info, guided) -> dict:
        end = J.robot_to_world(st.pose, np.asarray(wp)[-1])
        executed = J.classify_exit(st, end)
        cand_ends = J.robot_to_world(st.pose, np.asarray(info.candidates)[:, -1])
        cand_labels = J.classify_exits(st, cand_ends)
        return {
            "id": tr["id"], "index": tr["index"], "town": tr["town"], "lane": st.lane, "node": st.node,
            "n_exits": len(st.exit_nodes), "visited": tr["visited"], "executed": executed,
            "success": bool(executed >= 0 and executed != tr["visited"]),
            "end_world": end.round(3).tolist(), "end_robot": np.asarray(wp)[-1].round(3).tolist(),
            "cand_labels": cand_labels.tolist(),
            "cand_end_world": cand_ends.round(2).tolist(),
            "novelty": [float(v) for v in np.asarray(info.novelty)],
            "chosen": int(info.chosen), "guided": bool(info.guided), "spread": float(info.spread),
            "guided_calls": guided,
        }


def run(args):
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from tqdm import tqdm

    from vanderer_jax.cli import enable_compilation_cache
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env

    enable_compilation_cache()
    labels = [s for s in args.strategies.split(",") if s]
    bad = [s for s in labels if s not in VARIANTS]
    if bad:
        raise SystemExit(f"unknown strategies {bad}; choose from {', '.join(VARIANTS)}")
    town_names = [t for t in args.towns.split(",") if t]
    base = get_preset(args.preset).replace(guidance=parse_overrides(args.guidance),
                                           policy=parse_overrides(args.policy))
    env = make_env(tuple(town_names), base.env)
    trials = make_trials(args)
    os.makedirs(args.out_dir, exist_ok=True)
    for label in labels:
        path = os.path.join(args.out_dir, f"{label}{args.tag}.jsonl")
        done = done_ids(path)
        todo = [t for t in trials if t["id"] not in done]
        print(f"{label}: {len(trials) - len(todo)} of {len(trials)} trials done, {len(todo)} to run", flush=True)
        if not todo:
            continue
        runner = Runner(label, base, env, town_names)
        runner.args = args
        times = []
        with open(path, "a") as f:
            bar = tqdm(todo, desc=label, unit="trial", mininterval=5.0)
            for tr in bar:
                t0 = time.time()
                row = runner.trial(tr, args.seed)
                row["seconds"] = time.time() - t0
                row["strategy"] = label
                row["guidance"] = dataclasses.asdict(runner.cfg.guidance)
                row["sampler"] = [runner.cfg.policy.sampler, runner.cfg.policy.sampler_steps]
                f.write(json.dumps(row) + "\n")
                f.flush()
                times.append(row["seconds"])
                warm = times[1:] or times
                bar.set_postfix(s_per_trial=f"{np.median(warm):.1f}")
        warm = times[1:] or times
        print(f"{label}: {len(times)} trials, first (with compile) {times[0]:.1f} s, then median "
              f"{np.median(warm):.2f} s / mean {np.mean(warm):.2f} s per trial", flush=True)


# --------------------------------------------------------------------------------------------
# report


def wilson(k: int, n: int, z: float = 1.96):
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    den = 1 + z * z / n
    c = (p + z * z / (2 * n)) / den
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return c - h, c + h


def summarise(rows, trial_ids):
    rows = [r for r in rows if r["id"] in trial_ids]
    n = len(rows)
    k = sum(r["success"] for r in rows)
    lo, hi = wilson(k, n)
    out = {"trials": n, "successes": k, "rate": k / n if n else float("nan"), "wilson95": [lo, hi],
           "minus1": sum(r["executed"] < 0 for r in rows),
           "guided_at_decision": float(np.mean([r["guided"] for r in rows])) if n else float("nan")}
    # would any candidate have succeeded, and the top-scored one (where candidates are scored)?
    reach = [any(l >= 0 and l != r["visited"] for l in r["cand_labels"]) for r in rows]
    out["cands_reach_other"] = float(np.mean(reach)) if n else float("nan")
    top = []
    for r in rows:
        s = np.asarray(r["novelty"], np.float64)
        if np.any(np.isfinite(s)):
            lab = r["cand_labels"][int(np.argmax(np.where(np.isfinite(s), s, -np.inf)))]
            top.append(lab >= 0 and lab != r["visited"])
    out["top_scored_success"] = float(np.mean(top)) if top else float("nan")
    out["scored_trials"] = len(top)
    towns = {}
    for t in TOWNS:
        tr = [r for r in rows if r["town"] == t]
        if tr:
            towns[t] = {"trials": len(tr), "rate": float(np.mean([r["success"] for r in tr]))}
    out["towns"] = towns
    secs = [r["seconds"] for r in rows]
    out["seconds_per_trial_median"] = float(np.median(secs)) if secs else float("nan")
    return out


def report(args):
    trials = make_trials(args)
    ids = {t["id"] for t in trials}
    chance = float(np.mean([(len(t["state"].exit_nodes) - 1) / len(t["state"].exit_nodes) for t in trials]))
    labels = [s for s in args.strategies.split(",") if s]
    summ = {}
    for label in labels:
        rows = load_rows(os.path.join(args.out_dir, f"{label}{args.tag}.jsonl"))
        if rows:
            summ[label] = summarise(rows, ids)
    towns_ = [t for t in args.towns.split(",") if t]
    lines = [f"# Junction decision benchmark ({args.preset} preset)", "",
             f"{len(trials)} trials (town, approach, visited exit), the same for every strategy (seed "
             f"{args.seed}): the memory first sees {args.exit_calls} frames along the visited exit "
             f"({args.exit_spacing:g} m apart), then the approach's 3 context poses and the decision pose "
             f"{args.decision_before_end:g} m before the approach lane ends. Success = the executed plan's "
             f"end point lies in another exit; -1 = in the junction disc or back the way it came (failure). "
             f"A uniformly random exit choice succeeds {chance:.2f} of the time on these trials.", "",
             "| strategy | trials | success | 95 % Wilson | -1 | "
             + " | ".join(towns_) + " | candidates reach another exit | top-scored candidate succeeds | s / trial |",
             "|---|---|---|---|---|" + "---|" * len(towns_) + "---|---|---|"]
    for label, s in summ.items():
        lo, hi = s["wilson95"]
        per = " | ".join(f"{s['towns'][t]['rate']:.2f} ({s['towns'][t]['trials']})" if t in s["towns"] else "-"
                         for t in towns_)
        top = f"{s['top_scored_success']:.2f}" if s["scored_trials"] else "-"
        lines.append(f"| {NAMES.get(label, label)} | {s['trials']} | {s['rate']:.2f} | {lo:.2f}-{hi:.2f} "
                     f"| {s['minus1']} | {per} | {s['cands_reach_other']:.2f} | {top} "
                     f"| {s['seconds_per_trial_median']:.1f} |")
    lines += ["", "Per town: success rate (trials). 'candidates reach another exit': share of trials in which "
              "at least one of the decision call's last candidates ends in a non-visited exit; 'top-scored': "
              "the candidate with the highest score (info.novelty) does. s / trial: median, one CPU core.", ""]
    text = "\n".join(lines)
    stem = os.path.join(os.path.dirname(args.out_dir), f"junction_bench_{args.preset}{args.tag}")
    write_report(stem, text, {"args": vars(args), "chance": chance, "summary": summ})


def main(argv=None):
    args = parse_args(argv)
    if not args.report_only:
        run(args)
    report(args)


if __name__ == "__main__":
    main()
