"""The exploration driver: a policy (any guidance strategy) drives the car in an MJX town.

Two drivers over the same pure pieces:

- `explore(...)` / `explore_calls(...)`: a Python loop over policy calls that calls the jitted
  `env.step` and the jitted guided step, with a progress bar; records everything a run report
  needs; `explore_calls` stops cleanly between calls (Ctrl-C, a `stop()` hook) and keeps the
  calls done.
- `run_episode(...)`: the whole run as ONE jittable function (`lax.scan` over calls), for batched
  sweeps: `jax.jit(jax.vmap(run_episode, ...))` over seeds (and towns), as purejaxrl does.
- `Explorer`: the library loop, `reset(key)` / `step(state, key)`, each jitted once (the guided
  step and the simulation fused), for callers that drive the car call by call from their own code.

Both produce the same `EpisodeTrace` for the same key (tested). Both pass the guided step only
the newest camera frame: the context window lives, as VAE latents (NoMaD: raw frames), in the
carried `guidance.Memory` (`memory.context`), so each call encodes one frame instead of T+1.
The Python driver donates the memory's buffers to the step (the ring buffer is updated in place).
"""

from __future__ import annotations

import functools
import time
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax import guidance
from vanderer_jax.config import Preset


class EpisodeTrace(NamedTuple):
    """Per policy call records (leading axis = calls)."""

    positions: jax.Array  # (calls, substeps, 2) car position at every simulation step
    poses: jax.Array  # (calls, 3) pose after the call (evaluation only)
    waypoints: jax.Array  # (calls, H, 2) executed plan, robot frame at the call
    candidates: jax.Array  # (calls, N, H, 2)
    novelty: jax.Array  # (calls, N)
    chosen: jax.Array  # (calls,)
    guided: jax.Array  # (calls,)
    nonfinite: jax.Array  # (calls,)
    in_collision: jax.Array  # (calls,) the car ends the call in collision
    contact_steps: jax.Array  # (calls,) simulation steps of the call that ended in collision
    area_m2: jax.Array  # (calls,) explored area after each call
    path_length_m: jax.Array  # (calls,)
    executed_novelty: jax.Array  # (calls,) the executed plan's score (nan unless scored)
    nonfinite_frame: jax.Array  # (calls,) the camera frame's latent was not finite (kept out)
    bad_action: jax.Array  # (calls,) the env got non-finite waypoints (the car braked)
    start_pose: jax.Array  # (3,) pose at reset


def _pose(state):
    return state.info["pose"]


def _record(state, wp, info):
    return (state.info["substep_xy"], _pose(state), wp, info.candidates, info.novelty, info.chosen,
            info.guided, info.nonfinite, state.info["in_collision"],
            jnp.sum(state.info["substep_contact"]).astype(jnp.int32), state.metrics["area_m2"],
            state.metrics["path_length_m"], info.executed_novelty,
            jnp.asarray(False) if info.nonfinite_frame is None else info.nonfinite_frame,
            state.info["bad_action"])


def _idle_record(state, rec_struct):
    """What a call after the distance budget records: the car stands where it is, nothing is
    planned (zeros, -inf scores, chosen -1), the metrics stay as they are."""
    z = [jnp.zeros(x.shape, x.dtype) for x in rec_struct]
    f = dict(zip(EpisodeTrace._fields, z))
    f["positions"] = jnp.broadcast_to(_pose(state)[:2], f["positions"].shape).astype(f["positions"].dtype)
    f["poses"] = _pose(state).astype(f["poses"].dtype)
    f["novelty"] = jnp.full(f["novelty"].shape, -jnp.inf, f["novelty"].dtype)
    f["chosen"] = jnp.full((), -1, f["chosen"].dtype)
    f["executed_novelty"] = jnp.full((), jnp.nan, f["executed_novelty"].dtype)
    f["area_m2"] = state.metrics["area_m2"].astype(f["area_m2"].dtype)
    f["path_length_m"] = state.metrics["path_length_m"].astype(f["path_length_m"].dtype)
    return tuple(f[k] for k in EpisodeTrace._fields[: len(rec_struct)])


def run_episode(params: guidance.GuidanceParams, cfg: Preset, env, key, num_calls: int,
                reset_key=None, distance_m: float | None = None, skip_idle: bool = False):
    """A whole exploration run as one pure function (jit with cfg, env, num_calls, distance_m,
    skip_idle static).

    `distance_m`: the run's distance budget (the paper's protocol: every method drives the same
    distance). A call made once the path length has reached it is idle: no plan, no simulation,
    the metrics stay. `num_calls` is then the cap: a run that has not reached the budget by then
    ends there. The idle calls are computed and discarded (a select), unless `skip_idle`: then a
    `lax.cond` skips them, for a run that is not vmapped (under vmap a cond computes both
    branches anyway, and JAX's cond batching broadcasts the branch constants, which the
    renderer's custom_vmap inside `env.step` rejects).

    Returns (final env state, final memory, EpisodeTrace).
    """
    k_reset, k_run = jax.random.split(key) if reset_key is None else (reset_key, key)
    state = env.reset(k_reset)
    memory = guidance.init_memory(params, cfg)
    start = _pose(state)

    def active_call(state, memory, k):
        oracle = dict(env=env, env_state=state) if guidance.needs_env(cfg) else {}
        # newest frame only: the older context latents are cached in memory.context
        wp, memory, info = guidance.guided_step(params, cfg, state.obs["rgb"], memory, k, **oracle)
        state = env.step(state, wp)
        return (state, memory), _record(state, wp, info)

    def one_call(carry, k):
        state, memory = carry
        if distance_m is None:
            return active_call(state, memory, k)
        rec_struct = jax.eval_shape(active_call, state, memory, k)[1]
        done = state.metrics["path_length_m"] >= distance_m
        idle = lambda s, m, _: ((s, m), _idle_record(s, rec_struct))  # noqa: E731
        if skip_idle:
            return jax.lax.cond(done, idle, active_call, state, memory, k)
        return jax.tree.map(lambda a, b: jnp.where(done, a, b), idle(state, memory, k),
                            active_call(state, memory, k))

    (state, memory), rec = jax.lax.scan(one_call, (state, memory), jax.random.split(k_run, num_calls))
    return state, memory, EpisodeTrace(*rec, start_pose=start)


@functools.partial(jax.jit, static_argnames=("cfg", "env", "num_calls", "distance_m"))
def run_episode_jit(params, cfg, env, key, num_calls, distance_m=None):
    """`run_episode`, jitted, for one run (not vmapped: idle calls are skipped)."""
    return run_episode(params, cfg, env, key, num_calls, distance_m=distance_m, skip_idle=True)


class ExploreResult(NamedTuple):
    """What `explore_calls` returns. `state` and `trace` are those after the last completed call
    (None when none completed)."""

    state: Any
    trace: EpisodeTrace | None
    timing: dict
    frames: list
    calls_done: int
    interrupted: bool  # stopped early (KeyboardInterrupt, or `stop()` returned True)


def explore_calls(params: guidance.GuidanceParams, cfg: Preset, env, key, num_calls: int,
                  progress: bool = True, record_frames: bool = False, on_call=None, stop=None) -> ExploreResult:
    """The Python-loop driver, stoppable between policy calls.

    `on_call(calls_done)` runs after each call; `stop()` is asked before each call (True: stop).
    A KeyboardInterrupt inside a call ends the loop too: the result holds the calls completed
    before it (a call is recorded whole or not at all).
    """
    from tqdm.auto import tqdm

    k_reset, k_run = jax.random.split(key)
    recs, video, policy_s, env_s = [], [], [], []
    committed, start, interrupted = (None, 0), None, False
    bar = tqdm(total=num_calls, disable=not progress, desc=f"explore {cfg.guidance.strategy}", unit="call")
    try:
        step_env = jax.jit(env.step)
        oracle = guidance.needs_env(cfg)
        # memory is donated: the step updates the database and the latent cache in place
        step_policy = guidance.make_guided_step(cfg, donate=True, env=env if oracle else None)
        state = jax.jit(env.reset)(k_reset)
        memory = guidance.init_memory(params, cfg)
        start = _pose(state)
        keys = jax.random.split(k_run, num_calls)
        for i in range(num_calls):
            if stop is not None and stop():
                interrupted = True
                break
            t0 = time.perf_counter()
            wp, memory, info = step_policy(params, state.obs["rgb"], memory, keys[i], state if oracle else None)
            wp.block_until_ready()
            t1 = time.perf_counter()
            state = step_env(state, wp)
            state.obs["rgb"].block_until_ready()
            t2 = time.perf_counter()
            if record_frames:
                video.append(np.asarray(state.obs["rgb"]))
            policy_s.append(t1 - t0)
            env_s.append(t2 - t1)
            recs.append(_record(state, wp, info))
            committed = (state, len(recs))  # one store: an interrupt before it drops this call
            bar.update(1)
            if on_call is not None:
                on_call(i + 1)
    except KeyboardInterrupt:
        interrupted = True
    finally:
        bar.close()
    state, n = committed
    if n == 0:
        return ExploreResult(None, None, {}, [], 0, interrupted)
    recs, policy_s, env_s, video = recs[:n], policy_s[:n], env_s[:n], video[:n]
    trace = EpisodeTrace(*[jnp.stack(x) for x in zip(*recs)], start_pose=start)
    timing = {
        "first_policy_call_s": policy_s[0],  # includes compilation (or a persistent-cache load)
        "policy_call_s_median": float(np.median(policy_s[1:])) if n > 1 else policy_s[0],
        "env_call_s_median": float(np.median(env_s[1:])) if n > 1 else env_s[0],
    }
    return ExploreResult(state, trace, timing, video, n, interrupted)


def explore(params: guidance.GuidanceParams, cfg: Preset, env, key, num_calls: int,
            progress: bool = True, record_frames: bool = False):
    """Python-loop driver with a progress bar. Returns (final state, trace, timing, frames);
    a KeyboardInterrupt propagates (`explore_calls` keeps the calls done instead)."""
    r = explore_calls(params, cfg, env, key, num_calls, progress=progress, record_frames=record_frames)
    if r.interrupted:
        raise KeyboardInterrupt
    return r.state, r.trace, r.timing, r.frames


class ExplorerState(NamedTuple):
    """What `Explorer.step` carries from call to call."""

    env_state: Any  # brax State of the town environment (obs["rgb"] is the newest camera frame)
    memory: guidance.Memory  # database, CEM distribution, context latents, call counter


class ExplorerInfo(NamedTuple):
    waypoints: jax.Array  # (H, 2) executed plan, robot frame at the call
    guidance: guidance.StepInfo  # candidates, their scores, whether guidance acted, ...


class Explorer:
    """Drive one car call by call from Python, at one compile.

        explorer = Explorer(params, cfg, env)
        state = explorer.reset(jax.random.key(0))
        for key in jax.random.split(jax.random.key(1), 300):
            state, info = explorer.step(state, key)
        explorer.metrics(state)

    `reset` and `step` are jitted once each. `step` is the guided step followed by the 20
    simulation steps that track its plan, fused into one program, with the state donated (the
    database is updated in place: do not reuse a state after passing it to `step`). Inputs are
    placed on one device before the call, so a key from `jax.random.key`, a split, or numpy, and
    a state from `reset` or from a previous `step`, all hit the same compiled program (a jitted
    function compiles again when an input goes from uncommitted to committed).
    """

    def __init__(self, params: guidance.GuidanceParams, cfg: Preset, env, device=None):
        self.cfg, self.env = cfg, env
        self.device = device or jax.devices()[0]
        self.params = jax.device_put(params, self.device)
        oracle = guidance.needs_env(cfg)

        def reset(params, key):
            state = env.reset(key)
            return ExplorerState(state, guidance.init_memory(params, cfg))

        def step(params, state, key):
            wp, memory, info = guidance.guided_step(params, cfg, state.env_state.obs["rgb"], state.memory, key,
                                                    env=env if oracle else None,
                                                    env_state=state.env_state if oracle else None)
            return ExplorerState(env.step(state.env_state, wp), memory), ExplorerInfo(wp, info)

        self._reset = jax.jit(reset)
        self._step = jax.jit(step, donate_argnums=(1,))

    def _key(self, key):
        key = jnp.asarray(key) if isinstance(key, np.ndarray) else key
        if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
            if key.shape != (2,) or key.dtype != jnp.uint32:
                raise ValueError(f"key must be a jax.random.key (or a raw uint32 (2,) PRNGKey), got "
                                 f"{key.dtype}{tuple(key.shape)}")
            key = jax.random.wrap_key_data(key)
        return jax.device_put(key, self.device)

    def reset(self, key) -> ExplorerState:
        """The car at a start pose drawn from `key`, an empty memory."""
        return self._reset(self.params, self._key(key))

    def step(self, state: ExplorerState, key) -> tuple[ExplorerState, ExplorerInfo]:
        """One policy call: plan from the newest frame, then drive the plan (20 simulation steps)."""
        return self._step(self.params, jax.device_put(state, self.device), self._key(key))

    def metrics(self, state: ExplorerState) -> dict[str, float]:
        """Area (m^2), path length (m), APL (m), PF (%), contact share (%), collisions and calls so far."""
        m = {k: float(v) for k, v in state.env_state.metrics.items()}
        return {"area_m2": m["area_m2"], "path_length_m": m["path_length_m"], "apl_m": m["apl_m"],
                "pf_percent": m["pf_percent"], "contact_percent": m["contact_percent"],
                "collisions": int(m.get("collisions", 0)),
                "policy_calls": int(m["policy_calls"])}

    def compiles(self) -> int:
        """How many programs `step` has compiled (1 in a steady loop)."""
        return self._step._cache_size()


def summarize(state, trace: EpisodeTrace) -> dict[str, Any]:
    """Metrics of a run, as plain Python numbers (the paper's Area / APL / PF)."""
    m = {k: float(v) for k, v in state.metrics.items()}
    out = {
        "area_m2": m["area_m2"],
        "path_length_m": m["path_length_m"],
        "apl_m": m["apl_m"],
        "pf_percent": m["pf_percent"],
        "contact_percent": m.get("contact_percent", float("nan")),
        "collisions": m.get("collisions", float("nan")),
        "policy_calls": int(m["policy_calls"]),
        "guided_fraction": float(jnp.mean(trace.guided.astype(jnp.float32))),
        "nonfinite_calls": int(jnp.sum(trace.nonfinite)),
        "nonfinite_frames": int(jnp.sum(trace.nonfinite_frame)),
        "bad_action": int(jnp.sum(trace.bad_action)),
    }
    return out
