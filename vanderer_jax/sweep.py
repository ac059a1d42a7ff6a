"""Batched, resumable experiment sweeps over (method, town, seed).

Each (method, town, seed, cost) result is one JSON file written atomically (temp file +
os.replace) with the config, the weights' hashes, the git commit and the machine; a rerun skips
finished runs (unless `force`), so an interrupted sweep loses at most the runs in flight.

All seeds of one (method, town) run together as ONE jitted, vmapped episode
(`jit(vmap(run_episode))` over start-pose keys, as purejaxrl sweeps seeds). The start pose of
seed s is drawn from `key(s)`, the same for every method, so methods are compared from the same
starts.

On a CPU the cheaper path is one run at a time per core (`runs_per_batch=1`, one process per
core sharing the runs through claim files, `claim=True`; `experiments/_common.py --processes 2`):
batching gains nothing on two cores, and an unvmapped run's `lax.cond`s really skip work (the
variance gate's world model and matching, the calls after a distance budget `distance_m`).

Scale-out (`run_sweep(..., devices=...)`, `vanderer_jax.distributed`): the batch of environments
is sharded over a one-axis device mesh (``"batch"``). Keys (and town indices) are padded to a
multiple of the device count by repeating the last entry and placed with
``NamedSharding(mesh, P("batch"))``, parameters are replicated, the jitted vmapped episode runs
data-parallel, and the results are gathered back with the padding dropped. `devices=None` uses
every device of the job (`jax.devices()`: all hosts' devices after the opt-in
`distributed.maybe_initialize()`, env var ``VANDERER_DISTRIBUTED=1``).

With `group_towns=True` the runs of one (method, cost) in several towns are ONE batch as well:
the env is built over all the group's towns (`VandererEnv([towns])`, town arrays stacked and
padded, the town index an argument of reset), each environment carrying its town index; per-town
weights (the per-town policy fine-tunes) are stacked and each environment picks its town's. Towns
whose configs differ in anything but `env.town` stay separate groups. Off by default: results
agree with per-town groups to float tolerance, not bit for bit (different batch shapes).

Faults (docs/failures.md): an unreadable result file counts as not done (one line, rerun); temp
files of writes killed mid-write are removed from the runs folder; a folder that cannot be
written raises `SweepWriteError` naming it (before running, or at the failing write, keeping the
runs written); `num_calls` must be an int >= 1. Each run's metrics carry FAULT_COUNTS.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from typing import Iterable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax import distributed, explore, pretrained, strategies
from vanderer_jax.atomic import TMP_SUFFIX, atomic_write_bytes, atomic_write_json, clean_stale_temps
from vanderer_jax.config import Preset, cost_spec, parse_cost_spec

# counts a run's metrics carry beside the env's (written as ints): calls whose frame latent was
# not finite (kept out of the context and database), calls at which any non-finite value was seen
# and kept out (StepInfo.nonfinite), and calls whose plan the env found non-finite (it braked)
FAULT_COUNTS = ("nonfinite_frames", "nonfinite_calls", "bad_action")


class SweepWriteError(OSError):
    """The runs folder cannot be written (full disk, read-only, permissions): the message names it."""


class RunSpec(NamedTuple):
    method: str
    town: str
    seed: int
    cost: str | None = None  # VCM cost override "COST[+DESCRIPTOR]" (None = the preset's default)

    @property
    def run_id(self) -> str:
        c = f"_{self.cost}" if self.cost else ""
        return f"{self.method}{c}_{self.town}_s{self.seed}"


def result_path(out_dir: str, spec: RunSpec) -> str:
    return os.path.join(out_dir, f"{spec.run_id}.json")


def decisions_path(out_dir: str, spec: RunSpec) -> str:
    """The per-call decision record beside a run's JSON (`decisions_npz`)."""
    return os.path.join(out_dir, f"{spec.run_id}.decisions.npz")


def decisions_npz(trace, i: int) -> bytes:
    """Run i's decisions, per policy call, as a compressed npz (float16 where metres suffice):
    `cand_end` (calls, N, 2) the candidates' final waypoints and `executed` (calls, H, 2) the
    executed plan (robot frame of the call, metres), `scores` (calls, N) their scores (novelty;
    -inf where unscored), `chosen` (calls,) the executed candidate's index (-1: a fresh sample
    from the refitted distribution), `guided` (calls,) whether guidance changed the distribution,
    `executed_score` (calls,) the executed plan's own score (nan unless
    `GuidanceConfig.score_executed`), `poses` (calls, 3) float32 the car's pose after the call.""" 
    import io

    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        cand_end=np.asarray(trace.candidates[i][:, :, -1], np.float16),
        executed=np.asarray(trace.waypoints[i], np.float16),
        scores=np.asarray(trace.novelty[i], np.float16),
        chosen=np.asarray(trace.chosen[i], np.int16),
        guided=np.asarray(trace.guided[i], bool),
        executed_score=np.asarray(trace.executed_novelty[i], np.float16),
        poses=np.asarray(trace.poses[i], np.float32),
    )
    return buf.getvalue()


def read_result(path: str, log=None) -> dict | None:
    """A run's result JSON, or None (with one line to `log`, default print, naming the file) when
    it cannot be read: truncated, empty, not JSON or not a JSON object. Such a run counts as not done."""
    log = print if log is None else log
    try:
        with open(path) as f:
            res = json.load(f)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        log(f"sweep: {path} is unreadable ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}); "
            "treating the run as not done")
        return None
    if not isinstance(res, dict):
        log(f"sweep: {path} holds a JSON {type(res).__name__}, not a run's result; treating the run as not done")
        return None
    return res


class _CountBadActions:
    """The env with a running count of its per-call `bad_action` flag (non-finite waypoints: the
    car braked) in `info["bad_actions"]`; everything else delegated."""

    def __init__(self, env):
        self._env = env

    def reset(self, rng, *a, **k):
        s = self._env.reset(rng, *a, **k)
        return s.replace(info={**s.info, "bad_actions": jnp.zeros((), jnp.int32)})

    def step(self, state, action):
        s = self._env.step(state, action)
        bad = s.info.get("bad_action", jnp.zeros((), bool))
        return s.replace(info={**s.info, "bad_actions": state.info["bad_actions"] + bad.astype(jnp.int32)})

    def __getattr__(self, name):
        return getattr(self._env, name)


def _episode(params, cfg: Preset, env, key, num_calls: int, reset_key, distance_m=None, alone=False):
    """One run -> (metrics with FAULT_COUNTS, trace). `alone`: not vmapped (idle calls skipped)."""
    state, memory, trace = explore.run_episode(params, cfg, _CountBadActions(env), key, num_calls,
                                               reset_key=reset_key, distance_m=distance_m, skip_idle=alone)
    zero = jnp.zeros((), jnp.int32)
    frames = memory.nonfinite_frames if memory.nonfinite_frames is not None else zero
    metrics = {**state.metrics, "nonfinite_frames": frames,
               "nonfinite_calls": jnp.sum(trace.nonfinite).astype(jnp.int32),
               "bad_action": state.info["bad_actions"]}
    return metrics, trace


def seed_keys(seed: int):
    """(reset key, policy key) of a seed: the reset key fixes the start pose for every method."""
    base = jax.random.key(seed)
    return jax.random.fold_in(base, 0), jax.random.fold_in(base, 1)


def _episode_fn(cfg: Preset, env, num_calls: int):
    def one(params, reset_key, key):
        return _episode(params, cfg, env, key, num_calls, reset_key)

    return jax.jit(jax.vmap(one, in_axes=(None, 0, 0)))


def run_group(params, cfg: Preset, env, seeds: list[int], num_calls: int, mesh=None):
    """Run several seeds of one (method, town) as one vmapped episode; host-side results.

    With `mesh` (a `distributed.make_mesh(...)`, or an int / device list for one), the batch is
    sharded over the mesh's devices (see `run_batch`); without, one unsharded jit as before."""
    if mesh is not None:
        out = run_batch(params, cfg, env, seeds, num_calls, mesh)
        return out["metrics"], out["trace"], out["wall_s"]
    rk, pk = zip(*(seed_keys(s) for s in seeds))
    fn = _episode_fn(cfg, env, num_calls)
    t0 = time.perf_counter()
    metrics, trace = fn(params, jnp.stack(rk), jnp.stack(pk))
    jax.block_until_ready(metrics)
    wall = time.perf_counter() - t0
    metrics = jax.tree.map(np.asarray, metrics)
    trace = jax.tree.map(np.asarray, trace)
    return metrics, trace, wall


class _TownEnv:
    """The env with reset pinned to one (traced) town index; everything else delegated."""

    def __init__(self, env, town):
        self._env, self._town = env, town

    def reset(self, rng):
        return self._env.reset(rng, town_index=self._town)

    def __getattr__(self, name):
        return getattr(self._env, name)


def _sharded_episode_fn(cfg: Preset, env, num_calls: int, mesh, multi_town: bool,
                        stacked_params: bool, distance_m=None, batch: int = 2):
    rep, bat = distributed.replicated(mesh), distributed.batch_sharding(mesh)

    def one(params, reset_data, key_data, town):
        if stacked_params:  # per-town weights, stacked over the env's towns
            params = jax.tree.map(lambda x: x[town], params)
        e = _TownEnv(env, town) if multi_town else env
        return _episode(params, cfg, e, jax.random.wrap_key_data(key_data), num_calls,
                        jax.random.wrap_key_data(reset_data), distance_m, alone=batch == 1)

    if batch == 1:
        # one run: no vmap, so that lax.cond (the variance gate, the distance budget) really
        # skips work instead of running both branches and selecting
        def run(params, reset_data, key_data, town):
            out = one(params, reset_data[0], key_data[0], town[0])
            return jax.tree.map(lambda x: x[None], out)
    else:
        run = jax.vmap(one, in_axes=(None, 0, 0, 0))
    return jax.jit(run, in_shardings=(rep, bat, bat, bat), out_shardings=bat)


def run_batch(params, cfg: Preset, env, seeds: list[int], num_calls: int, mesh=None,
              town_index: list[int] | None = None, stacked_params: bool = False,
              distance_m: float | None = None, compiled_cache: dict | None = None) -> dict:
    """One sharded, jitted, vmapped episode over `seeds` (optionally each in its own town).

    mesh: a one-axis ``"batch"`` Mesh, or what `distributed.make_mesh` takes (None = every
    device). town_index: per-run index into `env.town_names` (a multi-town env), None = town 0.
    stacked_params: `params` leaves carry a leading town axis (per-town weights).
    distance_m: each run's distance budget (`explore.run_episode`; `num_calls` is then the cap).
    A batch of one runs unvmapped (its `lax.cond`s skip work).
    compiled_cache: a dict kept by the caller for one (cfg, env, params layout): batches of the
    same shape reuse its compiled program (`compile_s` is then 0).
    Returns host-side `metrics`, `trace` (padding dropped), `wall_s` (compile + run), `compile_s`,
    `run_s`, `devices` (mesh size), `padded` (batch size after padding), `sharded_over` (devices
    the outputs really spanned).
    """
    mesh = distributed.make_mesh(mesh)
    n = len(seeds)
    size = distributed.padded_size(n, mesh)
    rk, pk = zip(*(seed_keys(s) for s in seeds))
    rk = distributed.pad_batch(np.asarray(jax.random.key_data(jnp.stack(rk))), size)
    pk = distributed.pad_batch(np.asarray(jax.random.key_data(jnp.stack(pk))), size)
    multi_town = town_index is not None
    towns = distributed.pad_batch(np.asarray(town_index if multi_town else [0] * n, np.int32), size)
    bat, rep = distributed.batch_sharding(mesh), distributed.replicated(mesh)
    t0 = time.perf_counter()
    args = (distributed.put_tree(params, rep), distributed.put_global(rk, bat),
            distributed.put_global(pk, bat), distributed.put_global(towns, bat))
    key = (num_calls, mesh, multi_town, stacked_params, distance_m, size)
    compiled = None if compiled_cache is None else compiled_cache.get(key)
    if compiled is None:
        fn = _sharded_episode_fn(cfg, env, num_calls, mesh, multi_town, stacked_params, distance_m, size)
        compiled = fn.lower(*args).compile()
        if compiled_cache is not None:
            compiled_cache[key] = compiled
    t1 = time.perf_counter()
    metrics, trace = compiled(*args)
    jax.block_until_ready((metrics, trace))
    t2 = time.perf_counter()
    spans = len(jax.tree.leaves(metrics)[0].sharding.device_set)
    metrics, trace = distributed.gather((metrics, trace))
    metrics = {k: v[:n] for k, v in metrics.items()}
    trace = jax.tree.map(lambda x: x[:n], trace)
    return {"metrics": metrics, "trace": trace, "wall_s": t2 - t0, "compile_s": t1 - t0,
            "run_s": t2 - t1, "devices": mesh.size, "padded": size, "sharded_over": spans}


def config_dict(cfg: Preset) -> dict:
    return dataclasses.asdict(cfg)


def _as_json(x):
    return json.loads(json.dumps(x))


# Guidance fields that only the visual-curiosity score reads: a run of a strategy that scores no
# visual novelty does not go stale when they change (e.g. a new default cost).
VCM_FIELDS = ("cost", "top_k_fraction", "match_stride", "descriptor")
# guidance fields that only one strategy reads (strategies.Strategy.own_fields): a change in them
# leaves the other strategies' runs as they were (e.g. grad_vs_cem's matched grad_steps must not
# rerun VANDERER)
STRATEGY_ONLY_FIELDS = {f: tuple(s.name for s in strategies.REGISTRY.values() if f in s.own_fields)
                        for s0 in strategies.REGISTRY.values() for f in s0.own_fields}


# fields that change how a run is computed, not what: equal results up to float re-association
# (tests/test_world_model.py), so a change in them leaves finished runs as they were
EXECUTION_ONLY_FIELDS = ("world_model.unroll", "guidance.matching_kernel", "guidance.pair_batch", "env.batch_render")


def _config_diff(old, new, prefix="") -> list[str]:
    """Dotted keys where the stored config differs from the current one. Keys the stored one
    lacks are skipped: an option added later, at its default, leaves old runs as they were."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return [] if old == new else [prefix.rstrip(".")]
    out = []
    for k in old:
        if k in new:
            out += _config_diff(old[k], new[k], f"{prefix}{k}.")
        else:
            out.append(f"{prefix}{k}")
    return out


def stale_reason(result: dict, config: dict, weights, num_calls: int,
                 distance_m: float | None = None) -> str | None:
    """Why a finished run's JSON does not hold the run this sweep would make (None if it does):
    other weights, another call count, or a config that differs in a field the run's strategy
    reads. Reusing such a file would put numbers from other nets into a table that names the
    current ones."""
    if result.get("weights") != _as_json(weights):
        return f"weights {result.get('weights')} != {weights}"
    if result.get("policy_calls") != num_calls:
        return f"policy_calls {result.get('policy_calls')} != {num_calls}"
    if result.get("distance_budget_m") != distance_m:
        return f"distance budget {result.get('distance_budget_m')} != {distance_m}"
    diff = [k for k in _config_diff(_as_json(result.get("config") or {}), _as_json(config))
            if k not in EXECUTION_ONLY_FIELDS]
    method = result.get("method")
    spec = strategies.REGISTRY.get(method)
    if spec is not None and not spec.vcm:
        diff = [k for k in diff if k not in {f"guidance.{f}" for f in VCM_FIELDS}]
    diff = [k for k in diff if not (k.startswith("guidance.") and method not in
                                    STRATEGY_ONLY_FIELDS.get(k[len("guidance."):], (method,)))]
    return f"config differs in {diff}" if diff else None


def pending(specs: Iterable[RunSpec], out_dir: str, force: bool, current=None,
            num_calls: int | None = None, log=print, clean_before: float | None = None,
            distance_m: float | None = None) -> list[RunSpec]:
    """The specs to run: all with `force`, else those without a readable result file (a
    truncated, empty or non-JSON one is reported in one line and rerun), and (when
    `current(spec) -> (config_dict, weights_hashes)` is given) those whose file is stale.

    First removes the temp files of atomic writes killed mid-write from `out_dir` (those older
    than `clean_before`, a time.time(); None = now; `atomic.clean_stale_temps`)."""
    removed = clean_stale_temps(out_dir, clean_before)
    if removed:
        log(f"sweep: removed {len(removed)} stale temp file(s) of interrupted writes in {out_dir}: "
            + ", ".join(os.path.basename(p) for p in removed[:3]) + (" ..." if len(removed) > 3 else ""))
    todo = []
    for s in specs:
        path = result_path(out_dir, s)
        if force or not os.path.exists(path):
            todo.append(s)
            continue
        res = read_result(path, log)
        if res is None:
            todo.append(s)
        elif current is not None:
            why = stale_reason(res, *current(s), num_calls, distance_m)
            if why:
                log(f"sweep: {s.run_id} is stale ({why}); rerunning it")
                todo.append(s)
    return todo


CLAIM_SUFFIX = ".claim"


def _claim(out_dir: str, spec: RunSpec) -> bool:
    """Take `spec` for this process: True if this call created its claim file (atomic O_EXCL)."""
    try:
        os.close(os.open(os.path.join(out_dir, f".{spec.run_id}{CLAIM_SUFFIX}"), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
        return True
    except FileExistsError:
        return False


def clear_claims(out_dir: str) -> int:
    """Remove the claim files of a multi-process sweep (before it starts and after it ends: a claim
    left by a killed process would otherwise keep its run from ever being done)."""
    if not os.path.isdir(out_dir):
        return 0
    names = [f for f in os.listdir(out_dir) if f.startswith(".") and f.endswith(CLAIM_SUFFIX)]
    for f in names:
        os.remove(os.path.join(out_dir, f))
    return len(names)


def _check_writable(out_dir: str) -> None:
    """SweepWriteError naming `out_dir` unless a file can be created in it (before any run)."""
    import tempfile

    try:
        os.makedirs(out_dir, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".write_check.", suffix=TMP_SUFFIX, dir=out_dir)
        os.close(fd)
        os.remove(tmp)
    except OSError as e:
        raise SweepWriteError(e.errno, f"sweep: cannot write to the runs folder {out_dir} "
                                       f"({e.strerror or e}); nothing was run") from None


def _same_params(a, b) -> bool:
    la, lb = jax.tree.leaves(a), jax.tree.leaves(b)
    if jax.tree.structure(a) != jax.tree.structure(b) or len(la) != len(lb):
        return False
    return all(np.shape(x) == np.shape(y) and np.array_equal(np.asarray(x), np.asarray(y))
               for x, y in zip(la, lb))


def _group_specs(todo: list[RunSpec], group_towns: bool) -> dict[tuple, list[RunSpec]]:
    groups: dict[tuple, list[RunSpec]] = {}
    for s in todo:
        key = (s.method, s.cost) if group_towns else (s.method, s.cost, s.town)
        groups.setdefault(key, []).append(s)
    return groups


def run_sweep(specs: list[RunSpec], base_cfg: Preset, out_dir: str, num_calls: int,
              force: bool = False, weights_dir: str | None = None, random_init: bool = False,
              keep_trace: bool = True, progress: bool = True, make_env=None,
              devices=None, group_towns: bool = False, distributed_init: bool | None = None,
              distance_m: float | None = None, runs_per_batch: int | None = None,
              claim: bool = False):
    """Run every pending spec; returns the list of result dicts that now exist for `specs`.

    distance_m: the distance budget of every run (`explore.run_episode`); `num_calls` is then the
    cap. runs_per_batch: at most this many runs per batched program (None = a whole group); 1
    runs each run alone, unvmapped (its `lax.cond`s skip work: the cheaper path on a CPU) and
    written as soon as it ends. claim: several processes share the sweep: each run is taken by
    the first process that creates its claim file (`_claim`; needs runs_per_batch=1), so each run
    is done once whichever process gets to it; the launcher removes the claims (`clear_claims`).

    devices: None = every device of the job, an int n = the first n, a device list, or a Mesh;
    each group's batch is sharded over them (module docstring). group_towns: batch the towns of
    one (method, cost) together (module docstring). distributed_init: start multi-host JAX first
    (None = only if ``VANDERER_DISTRIBUTED=1``; see `distributed.maybe_initialize`).
    """
    from tqdm.auto import tqdm

    from vanderer_jax.env import make_env as default_make_env
    from vanderer_jax.machine import git_commit, machine_name

    if not isinstance(num_calls, (int, np.integer)) or isinstance(num_calls, bool) or num_calls < 1:
        raise ValueError(f"run_sweep: num_calls must be an int >= 1 (policy calls per run), got {num_calls!r}")
    start = time.time()
    distributed.maybe_initialize(distributed_init)
    make_env = make_env or default_make_env
    mesh = distributed.make_mesh(devices)
    writer = distributed.is_writer()
    commit, machine = git_commit(), machine_name()
    done: dict[str, dict] = {}
    setups: dict[tuple, tuple] = {}

    def setup(method, cost, town):
        key = (method, cost, town)
        if key not in setups:
            setups[key] = _setup(method, cost, town)
        return setups[key]

    def _setup(method, cost, town):
        g = {"strategy": method}
        if cost:
            g.update(parse_cost_spec(cost))  # "paper" = the literal cost (per-patch descriptor)
        cfg = base_cfg.replace(guidance=g, env={"town": town})
        if random_init:
            params, hashes = pretrained.random_params(cfg, jax.random.key(0), method), "random-init"
        else:
            params, cfg, manifests = pretrained.load_params(cfg, method, town=town, weights_dir=weights_dir)
            hashes = {k: v.get("sha256", "?")[:16] for k, v in manifests.items()}
        return cfg, params, hashes

    def current(spec):
        cfg, _, hashes = setup(spec.method, spec.cost, spec.town)
        return config_dict(cfg), hashes

    if runs_per_batch is not None and (not isinstance(runs_per_batch, (int, np.integer)) or runs_per_batch < 1):
        raise ValueError(f"run_sweep: runs_per_batch must be an int >= 1 or None, got {runs_per_batch!r}")
    if claim and runs_per_batch != 1:
        raise ValueError("run_sweep: claim=True shares runs between processes one by one: it needs runs_per_batch=1")
    if distance_m is not None and not (np.isfinite(distance_m) and distance_m > 0):
        raise ValueError(f"run_sweep: distance_m must be a positive number of metres or None, got {distance_m!r}")
    todo = pending(specs, out_dir, force, current=current, num_calls=num_calls,
                   log=print if writer else (lambda *_: None), clean_before=start, distance_m=distance_m)
    if writer and todo:
        _check_writable(out_dir)
    written = 0
    bar = tqdm(total=len(todo), disable=not progress or not writer, desc="sweep", unit="run")

    # batches: (method, cost, [towns], [per-town cfg], [per-town params], [per-town hashes], [specs])
    batches = []
    for (method, cost, *_), group in _group_specs(todo, group_towns).items():
        towns = list(dict.fromkeys(s.town for s in group))
        sets = {t: setup(method, cost, t) for t in towns}
        # towns whose configs differ beyond env.town cannot share one compile
        parts: list[list[str]] = []
        for t in towns:
            for part in parts:
                if sets[t][0].replace(env={"town": part[0]}) == sets[part[0]][0]:
                    part.append(t)
                    break
            else:
                parts.append([t])
        for part in parts:
            runs = [s for s in group if s.town in part]
            step = runs_per_batch or len(runs)
            for i in range(0, len(runs), step):
                batches.append((method, cost, part, runs[i:i + step], sets))

    envs: dict[tuple, tuple] = {}  # (method, cost, towns) -> (env, compiled programs): one compile each
    for method, cost, towns, group, sets in batches:
        if claim and not _claim(out_dir, group[0]):
            bar.update(len(group))  # another process of this sweep runs it
            continue
        towns = [t for t in towns if any(s.town == t for s in group)]  # a slice may hold fewer
        cfg0 = sets[towns[0]][0]
        multi = len(towns) > 1
        ekey = (method, cost, tuple(towns))
        if ekey not in envs:
            envs[ekey] = (make_env(tuple(towns) if multi else towns[0], cfg0.env), {})
        env, compiled_cache = envs[ekey]
        plist = [sets[t][1] for t in towns]
        stacked = multi and not all(_same_params(plist[0], p) for p in plist[1:])
        params = jax.tree.map(lambda *x: np.stack([np.asarray(v) for v in x]), *plist) if stacked else plist[0]
        seeds = [s.seed for s in group]
        tidx = [towns.index(s.town) for s in group] if multi else None
        bar.set_postfix_str(f"{method}{'/' + cost if cost else ''} {','.join(towns)} "
                            f"runs={len(group)} devices={mesh.size}")
        out = run_batch(params, cfg0, env, seeds, num_calls, mesh, town_index=tidx, stacked_params=stacked,
                        distance_m=distance_m, compiled_cache=compiled_cache)
        metrics, trace, wall = out["metrics"], out["trace"], out["wall_s"]
        for i, spec in enumerate(group):
            cfg, _, hashes = sets[spec.town]
            m = {k: (int(v[i]) if k in FAULT_COUNTS else float(v[i])) for k, v in metrics.items()}
            res = {
                "run_id": spec.run_id, "method": method, "town": spec.town, "seed": spec.seed,
                "cost": cost_spec(cfg.guidance), "policy_calls": num_calls, "metrics": m,
                "distance_budget_m": distance_m,
                "wall_s_group": wall, "seeds_in_group": len(group),
                # per call made (a run with a distance budget makes fewer calls than its cap)
                "seconds_per_call": wall / max(1.0, float(np.mean(metrics["policy_calls"]))),
                "compile_s_group": out["compile_s"], "towns_in_group": list(towns),
                "devices": out["devices"], "sharded_over": out["sharded_over"],
                "batch_padded": out["padded"],
                "config": config_dict(cfg), "weights": hashes, "git_commit": commit,
                "machine": machine, "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            }
            if keep_trace:
                res["trace"] = {
                    "area_m2": np.round(trace.area_m2[i].astype(np.float64), 2).tolist(),
                    "path_length_m": np.round(trace.path_length_m[i].astype(np.float64), 3).tolist(),
                    "positions": np.round(trace.positions[i].reshape(-1, 2), 2).tolist(),
                    "start_pose": trace.start_pose[i].tolist(),
                    "guided": trace.guided[i].astype(int).tolist(),
                    "contact_steps": np.asarray(trace.contact_steps[i]).astype(int).tolist(),
                    "executed_novelty": [None if not np.isfinite(v) else round(float(v), 4)
                                         for v in np.asarray(trace.executed_novelty[i])],
                }
            done[spec.run_id] = res
            if writer:  # one process writes in a multi-process job
                try:
                    if keep_trace:  # first, so that a result file never lacks its decisions
                        atomic_write_bytes(decisions_path(out_dir, spec), decisions_npz(trace, i))
                    # compact: a run's trace is ~6k numbers; one per line tripled the files' size
                    atomic_write_json(result_path(out_dir, spec), res, indent=None, sort_keys=False)
                except OSError as e:  # full disk, read-only folder: say where, keep what is written
                    bar.close()
                    raise SweepWriteError(e.errno, f"sweep: cannot write {spec.run_id} to the runs folder "
                                                   f"{out_dir} ({e.strerror or e}); the {written} run(s) "
                                                   "written before are kept, rerun to do the rest") from None
                written += 1
            bar.update(1)
    bar.close()
    out_list = []
    for s in specs:  # as written (JSON types); a non-writing process returns its own copies
        res = read_result(result_path(out_dir, s), log=print if writer else (lambda *_: None))
        if res is not None:
            out_list.append(res)
        elif s.run_id in done:
            out_list.append(done[s.run_id])
    return out_list
