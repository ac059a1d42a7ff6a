"""One guided step of VANDERER and of every baseline / ablation, as ONE jitted pure function.

`guided_step(params, cfg, frames, memory, key) -> (waypoints, memory, info)` does DESIGN.md
section 1 steps 1-6: VAE encode of the context frames (or of the newest frame only, see below),
context transformer, N initial noises from the persistent CEM distribution, the policy's sampler
for all candidates, world-model rollout of all candidates, curiosity (VCM) novelty of the final
predicted latents against the database, L CEM iterations with a variance gate, the executed
sample, the database insert and the periodic reset.

The sampler (`cfg.policy.sampler`) is deterministic DDIM by default: the initial noise x_T alone
decides a candidate's plan, so the executed noise, drawn from the refitted distribution, goes
through the same map as the candidates did and CEM moves the executed plan. With the literal
"ddpm" sampler the per-step chain noise decides the mode at K = 10 (x_{K-1} = 0.155 x0_hat +
0.031 x_T + 0.987 z), so CEM over x_T cannot steer it; it is kept for the literal comparison.

The strategy (`cfg.guidance.strategy`, static) picks the baseline; all share this one function:

  vanderer   CEM over the DP's initial noise, VCM novelty (ours)
  no_frm     vanderer with index-aligned L2 instead of reciprocal matching (ablation)
  greedy     N candidates from N(0, I), the most novel is executed; no CEM, no persistence
  random     NoMaD*: one DP sample from N(0, I)
  rnd        DP-RND: N candidates scored by Random Network Distillation error of their predicted
             future; the predictor is trained online on the database inside the same jit
  no_dp      Gaussian action candidates in normalised action space + CEM over actions
  nomad      the EfficientNet NoMaD policy on raw frames, first of `nomad_samples` samples
  grad       gradient ascent on a smooth novelty w.r.t. the noise mean, through DP, WM and VCM
  vanderer_nomad  vanderer with NoMaD's policy (raw frames, EfficientNet) in place of ours: CEM
             over NoMaD's initial noise; the world model and the VCM still work on VAE latents
  oracle_wm  DIAGNOSTIC (privileged): as vanderer, but each candidate's future view is rendered by
             the simulator at the candidate's planned end pose, then VAE-encoded
  oracle_novelty  DIAGNOSTIC (privileged): as vanderer, but candidates are scored by geometric
             novelty: distance of their true end point to the nearest visited position
  oracle_path  DIAGNOSTIC upper bound (privileged): as greedy, but the executed candidate is the
             one whose whole path crosses the most not-yet-visited coverage cells (the metric's own
             4 m grid), so it maximises the area metric one plan ahead

The oracles need the environment (static) and its state: `guided_step(..., env=env,
env_state=state)`. They read the evaluation-only pose, so they are upper bounds, never methods.

Memory is a fixed-shape pytree, so one compile serves every call and `vmap` batches environments.

Faults (docs/failures.md). Frames must be uint8 and memory must fit the config (static checks
at trace time: a one-line ValueError). A non-finite frame latent never enters the context or the
database: the call plans from the previous context (`StepInfo.nonfinite_frame`, counted in
`Memory.nonfinite_frames`). A non-finite executed plan becomes a stop (all zeros; NoMaD: its first
finite sample). Either sets `StepInfo.nonfinite`. All guards are selects: finite inputs give the
same numbers as without them.

Latent cache. `frames` may be either
  (T+1, S, S, 3) uint8, the context frames oldest first: all T+1 are VAE-encoded (the original
             semantics) and their latents replace `memory.context`; or
  (S, S, 3) uint8, the NEWEST frame only: only it is encoded; its latent is pushed onto the
             context latents carried in `memory.context` (oldest out). On the first such call
             (`memory.has_context` False) it fills the whole window, as the drivers' first-frame
             padding did. This saves T VAE encodes per call; the drivers use it.
The choice is static (by `frames.ndim`), so each form compiles once. NoMaD works on raw frames:
for it `memory.context` holds the (T+1, S, S, 3) uint8 frames instead of latents, and for
vanderer_nomad, which needs both, the pair (frames, latents).
"""

from __future__ import annotations

import functools
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from vanderer_jax import cem, matching, policy, strategies, world_model
from vanderer_jax.config import Preset
from vanderer_jax.nets import rnd as rnd_net
from vanderer_jax.nets import vae as vae_net


class GuidanceParams(NamedTuple):
    """Every network's parameters that a guided step may need (unused ones may be None)."""

    vae: Any
    policy: Any = None
    world_model: Any = None
    nomad: Any = None
    rnd_target: Any = None  # fixed random target of DP-RND
    rnd_predictor_init: Any = None  # initial predictor of DP-RND (trained online in memory)


class Memory(NamedTuple):
    """Everything a guided step carries to the next one. Fixed shapes."""

    database: jax.Array  # (M, h, w, c) past latents (db_policy "thin": oldest first; "ring": ring buffer)
    valid: jax.Array  # (M,) bool
    insert_at: jax.Array  # () int32, next slot
    cem: cem.CEMState  # noise (or action) distribution, (2H,)
    calls: jax.Array  # () int32, policy calls so far
    rnd_predictor: Any  # DP-RND predictor params (None otherwise)
    rnd_opt: Any  # its optax state
    visited: Any = None  # oracle_novelty: (V, 2) visited positions ring buffer (None otherwise)
    visited_valid: Any = None  # (V,) bool
    # Latent cache: the context window of the last call, oldest first, the current view last.
    # (T+1, h, w, c) float32 VAE latents; nomad: (T+1, S, S, 3) uint8 raw frames;
    # vanderer_nomad: the pair (raw frames, latents).
    context: Any = None
    has_context: Any = None  # () bool: `context` holds real frames (False until the first call)
    db_stride: Any = None  # set by init_memory; () int32: calls between database inserts now (doubles at each thinning)
    # () int32: calls whose frame latents were not finite (kept out of the context and database)
    nonfinite_frames: Any = None


class StepInfo(NamedTuple):
    novelty: jax.Array  # (N,) scores of the last CEM iteration's candidates (-inf where unscored:
    # strategies without scores, and CEM iterations whose variance gate was shut)
    candidates: jax.Array  # (N, H, 2) candidate waypoints of the last iteration (metres)
    chosen: jax.Array  # () int32, index of the executed candidate when one was executed, else -1
    executed_novelty: jax.Array  # () novelty of the executed plan as the VCM scored it (nan if unscored)
    guided: jax.Array  # () bool: guidance changed the distribution this call
    nonfinite: jax.Array  # () bool: non-finite values (frame latent, scores or plan) were seen and kept out
    spread: jax.Array  # () metres: std of the candidates' final waypoints
    # () bool: the frame's latent was not finite: the previous context was kept, nothing inserted
    nonfinite_frame: Any = None


def _num_candidates(cfg: Preset) -> int:
    return cfg.guidance.nomad_samples if cfg.guidance.strategy == "nomad" else cfg.guidance.num_candidates


def _denoiser_config(cfg: Preset):
    """The config of the diffusion policy whose noise the strategy searches over."""
    if cfg.guidance.strategy != "vanderer_nomad":
        return cfg.policy
    n, p = cfg.nomad, cfg.policy
    # the world model is trained on our policy's horizon and context window
    # (and both nets see the same frames)
    mine, theirs = (p.horizon, p.context_frames, cfg.vae.image_size), (n.horizon, n.context_frames, n.image_size)
    if mine != theirs:
        raise ValueError("strategy 'vanderer_nomad' needs nomad's (horizon, context_frames, image_size) "
                         f"to equal (policy.horizon, policy.context_frames, vae.image_size): {theirs} vs {mine}")
    return n


def _rnd_optimizer(cfg: Preset):
    return optax.adam(cfg.guidance.rnd_lr)


def init_memory(params: GuidanceParams, cfg: Preset) -> Memory:
    """A fresh memory: empty database, N(0, I) distribution, zero calls."""
    g = cfg.guidance
    latent_shape = cfg.vae.latent_shape
    if g.strategy == "rnd":
        if params.rnd_predictor_init is None:
            raise ValueError("strategy 'rnd' needs GuidanceParams.rnd_predictor_init and rnd_target")
        pred = params.rnd_predictor_init
        opt = _rnd_optimizer(cfg).init(pred)
    else:
        pred, opt = None, None
    visited = visited_valid = None
    if g.strategy == "oracle_novelty":
        visited = jnp.zeros((g.visited_capacity, 2), jnp.float32)
        visited_valid = jnp.zeros((g.visited_capacity,), bool)
    t1 = cfg.policy.context_frames
    s = cfg.nomad.image_size
    raw = jnp.zeros((cfg.nomad.context_frames, s, s, 3), jnp.uint8)
    lat = jnp.zeros((t1, *latent_shape), jnp.float32)
    context = {"nomad": raw, "vanderer_nomad": (raw, lat)}.get(g.strategy, lat)
    return Memory(
        visited=visited,
        visited_valid=visited_valid,
        context=context,
        has_context=jnp.zeros((), bool),
        database=jnp.zeros((g.db_capacity, *latent_shape), jnp.float32),
        valid=jnp.zeros((g.db_capacity,), bool),
        insert_at=jnp.zeros((), jnp.int32),
        cem=cem.init(2 * _denoiser_config(cfg).horizon),
        calls=jnp.zeros((), jnp.int32),
        db_stride=jnp.asarray(g.db_stride, jnp.int32),
        nonfinite_frames=jnp.zeros((), jnp.int32),
        rnd_predictor=pred,
        rnd_opt=opt,
    )


# --------------------------------------------------------------------------------------------
# building blocks (each pure; `benchmarks/guidance_latency.py` times them one by one)


def encode_frames(params: GuidanceParams, cfg: Preset, frames: jax.Array) -> jax.Array:
    """(T+1, S, S, 3) uint8 -> (T+1, h, w, c) scaled latents."""
    return vae_net.vae_encode(params.vae, cfg.vae, frames)


def push_context(context, has_context, new):
    """Slide a context window (F, ...) by one: oldest out, `new` (...) in; fill it if empty."""
    pushed = jnp.concatenate([context[1:], new[None].astype(context.dtype)], axis=0)
    filled = jnp.broadcast_to(new[None].astype(context.dtype), context.shape)
    return jnp.where(has_context, pushed, filled)


def _check_cache(memory: Memory) -> None:
    if memory.context is None or memory.has_context is None:
        raise ValueError("a newest-frame-only call needs memory.context (the latent cache): build the "
                         "memory with init_memory(params, cfg), or pass all (T+1, S, S, 3) context frames")


def context_latents(params: GuidanceParams, cfg: Preset, frames, memory: Memory):
    """The call's context latents (T+1, h, w, c) and the memory with its latent cache updated.

    frames (T+1, S, S, 3): encode all (no cache); frames (S, S, 3): encode only this newest
    frame and push its latent onto `memory.context`.
    """
    if frames.ndim == 4:
        latents = encode_frames(params, cfg, frames)
    elif frames.ndim == 3:
        _check_cache(memory)
        z = encode_frames(params, cfg, frames[None])[0]
        latents = push_context(memory.context, memory.has_context, z)
    else:
        raise ValueError(f"frames must be (T+1, S, S, 3) context frames or (S, S, 3) the newest frame, "
                         f"got shape {tuple(frames.shape)}")
    return latents, memory._replace(context=latents, has_context=jnp.ones((), bool))


def context_frames_raw(frames, memory: Memory):
    """NoMaD's raw-frame context window (T+1, S, S, 3) uint8, from all frames or the newest one."""
    if frames.ndim == 4:
        ctx = frames
    elif frames.ndim == 3:
        _check_cache(memory)
        ctx = push_context(memory.context, memory.has_context, frames)
    else:
        raise ValueError(f"frames must be (T+1, S, S, 3) context frames or (S, S, 3) the newest frame, "
                         f"got shape {tuple(frames.shape)}")
    return ctx, memory._replace(context=ctx, has_context=jnp.ones((), bool))


def noise_to_waypoints(params, cfg: Preset, c_t, noise_flat, chain_noise):
    """(N, 2H) initial noises -> (N, H, 2) waypoints (metres, robot frame)."""
    n = noise_flat.shape[0]
    x_T = noise_flat.reshape(n, cfg.policy.horizon, 2)
    actions = policy.denoise_actions(params.policy, cfg.policy, c_t, x_T, chain_noise)
    return policy.deltas_to_waypoints(policy.unnormalize_deltas(actions, cfg.policy), cfg.policy)


def nomad_noise_to_waypoints(params, cfg: Preset, c_t, noise_flat, chain_noise):
    """(N, 2H) initial noises -> (N, H, 2) waypoints of the NoMaD policy (nomad, vanderer_nomad)."""
    n = noise_flat.shape[0]
    x_T = noise_flat.reshape(n, cfg.nomad.horizon, 2)
    actions = policy.denoise_actions_nomad(params.nomad, cfg.nomad, c_t, x_T, chain_noise)
    return policy.deltas_to_waypoints(policy.unnormalize_deltas(actions, cfg.nomad), cfg.nomad)


def actions_to_waypoints(cfg: Preset, actions_flat):
    """no_dp: (N, 2H) normalised actions (clipped to [-1, 1]) -> (N, H, 2) waypoints."""
    n = actions_flat.shape[0]
    a = jnp.clip(actions_flat.reshape(n, cfg.policy.horizon, 2), -1.0, 1.0)
    return policy.deltas_to_waypoints(policy.unnormalize_deltas(a, cfg.policy), cfg.policy)


def imagine_latents(params, cfg: Preset, latents, waypoints, key):
    """World-model rollout of every candidate: (N, H / rollout_stride, h, w, c) predicted latents."""
    keys = jax.random.split(key, waypoints.shape[0])
    roll = functools.partial(
        world_model.rollout, params.world_model, cfg.world_model, latents,
        rollout_stride=cfg.guidance.rollout_stride,
    )
    return jax.vmap(lambda w, k: roll(w, k))(waypoints, keys)


def imagine_final_latents(params, cfg: Preset, latents, waypoints, key):
    """World-model rollout of every candidate; returns each one's final predicted latent."""
    return imagine_latents(params, cfg, latents, waypoints, key)[:, -1]


def score_novelty(cfg: Preset, final_latents, memory: Memory, cost: str | None = None):
    """VCM novelty of (N, h, w, c) against the database: (N,), +inf where nothing is known."""
    g = cfg.guidance
    h, w, _ = cfg.vae.latent_shape
    cost = cost or ("aligned_l2" if g.strategy == "no_frm" else g.cost)
    desc = functools.partial(matching.descriptors_for_cost, cost=cost, descriptor=g.descriptor)
    return matching.novelty(desc(final_latents), desc(memory.database), memory.valid, g.top_k(h * w),
                            cost=cost, stride=g.match_stride)


def candidate_spread(waypoints):
    """Std of the candidates' final waypoints, metres (the variance gate's statistic)."""
    return jnp.sqrt(jnp.sum(jnp.var(waypoints[:, -1, :], axis=0)))


def soft_novelty(cfg: Preset, final_latents, memory: Memory):
    """A smooth stand-in of the match-fraction novelty, for gradient guidance (on the
    configured patch descriptors, as the VCM).

    Soft mutual nearest neighbours: P_ab (softmax over b of -d/tau) times P_ba; the soft match
    fraction is the mean over query patches of sum_j P_ab[i, j] P_ba[j, i]. Soft-min over the
    valid database entries with the same temperature.
    """
    tau = cfg.guidance.soft_temperature
    desc = functools.partial(matching.patch_descriptors, descriptor=cfg.guidance.descriptor)

    def pair(q, e):
        a, b = q.reshape(-1, q.shape[-1]), e.reshape(-1, e.shape[-1])
        d = jnp.sqrt(matching.pairwise_sq_dists(a, b) + 1e-8)
        scale = jnp.mean(d) + 1e-6
        p_ab = jax.nn.softmax(-d / (tau * scale), axis=1)
        p_ba = jax.nn.softmax(-d / (tau * scale), axis=0)
        return 1.0 - jnp.mean(jnp.sum(p_ab * p_ba, axis=1))

    dist = jax.vmap(lambda q: jax.vmap(lambda e: pair(q, e))(desc(memory.database)))(desc(final_latents))
    dist = jnp.where(memory.valid[None, :], dist, jnp.inf)
    # soft-min: -tau_s * logsumexp(-d / tau_s)
    t = 0.02
    return -t * jax.nn.logsumexp(-dist / t, axis=1)


def end_poses(pose, waypoints):
    """World-frame poses [x, y, yaw] at the candidates' last waypoints (heading of the last segment)."""
    x, y, yaw = pose[0], pose[1], pose[2]
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    last = waypoints[:, -1]
    prev = waypoints[:, -2] if waypoints.shape[1] > 1 else jnp.zeros_like(last)
    seg = last - prev
    wx = x + c * last[:, 0] - s * last[:, 1]
    wy = y + s * last[:, 0] + c * last[:, 1]
    return jnp.stack([wx, wy, yaw + jnp.arctan2(seg[:, 1], seg[:, 0])], axis=-1)


def path_points(pose, waypoints, per_segment: int = 16):
    """World-frame points along each candidate's path from the car through its waypoints:
    (N, H, 2) robot frame -> (N, H * per_segment + 1, 2). 16 points per segment sample a ~5 m
    step every 0.3 m and the longest step the action box allows (~32 m) every 2 m, finer than a
    4 m coverage cell."""
    h = waypoints.shape[1]
    per = int(per_segment)
    pts = jnp.concatenate([jnp.zeros_like(waypoints[:, :1]), waypoints], axis=1)  # start at the car
    t = jnp.arange(per, dtype=jnp.float32) / per
    dense = pts[:, :-1, None, :] + t[None, None, :, None] * (pts[:, 1:, None, :] - pts[:, :-1, None, :])
    dense = jnp.concatenate([dense.reshape(waypoints.shape[0], h * per, 2), waypoints[:, -1:]], axis=1)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    wx = pose[0] + c * dense[..., 0] - s * dense[..., 1]
    wy = pose[1] + s * dense[..., 0] + c * dense[..., 1]
    return jnp.stack([wx, wy], axis=-1)


def unvisited_cells_crossed(coverage, points):
    """Distinct not-yet-visited coverage cells under each (N, P, 2) path: (N,) float32."""
    from vanderer_jax.env.coverage import cell_of

    iy, ix, inside = cell_of(coverage, points)
    gh, gw = coverage.visited.shape
    iyc, ixc = jnp.clip(iy, 0, gh - 1), jnp.clip(ix, 0, gw - 1)
    new = inside & ~coverage.visited[iyc, ixc]
    ids = jnp.sort(jnp.where(new, iyc * gw + ixc, -1), axis=1)
    first = jnp.concatenate([jnp.ones_like(ids[:, :1], bool), ids[:, 1:] != ids[:, :-1]], axis=1)
    return jnp.sum(first & (ids >= 0), axis=1).astype(jnp.float32)


def geometric_novelty(points, visited, valid):
    """Distance of each (N, 2) point to the nearest valid visited position; +inf if none."""
    d2 = jnp.sum((points[:, None, :] - visited[None, :, :]) ** 2, axis=-1)
    d2 = jnp.where(valid[None, :], d2, jnp.inf)
    return jnp.sqrt(jnp.min(d2, axis=1))


# --------------------------------------------------------------------------------------------
# the guided step


def _insert(memory: Memory, cfg: Preset, latent, ok=True) -> Memory:
    """Insert `latent` if this call is on the insert grid and `ok` (its frame was finite)."""
    g = cfg.guidance
    stride = memory.db_stride
    do = ((memory.calls % stride) == 0) & ok
    i = memory.insert_at
    db = jnp.where(do, memory.database.at[i].set(latent), memory.database)
    valid = jnp.where(do, memory.valid.at[i].set(True), memory.valid)
    if g.db_policy == "ring":
        nxt = jnp.where(do, (i + 1) % g.db_capacity, i)
        return memory._replace(database=db, valid=valid, insert_at=nxt.astype(jnp.int32))
    # "thin": entries in insertion order, one every `stride` calls from call 0. When full, keep
    # the even ones (calls 0, 2 stride, 4 stride, ...) in the first half and double the stride:
    # the next insert falls on the doubled grid, so the spacing stays uniform over the whole run.
    nxt = i + do.astype(jnp.int32)
    full = nxt >= g.db_capacity
    half = g.db_capacity // 2
    thin_db = jnp.concatenate([db[0::2], jnp.zeros_like(db[:half])], axis=0)
    thin_valid = jnp.concatenate([valid[0::2], jnp.zeros_like(valid[:half])], axis=0)
    return memory._replace(database=jnp.where(full, thin_db, db), valid=jnp.where(full, thin_valid, valid),
                           insert_at=jnp.where(full, half, nxt).astype(jnp.int32),
                           db_stride=jnp.where(full, 2 * stride, stride).astype(jnp.int32))


def _train_rnd(params: GuidanceParams, cfg: Preset, memory: Memory) -> Memory:
    """A few optax steps of the RND predictor on the valid database entries."""
    opt = _rnd_optimizer(cfg)
    w = memory.valid.astype(jnp.float32)

    def loss_fn(pred):
        err = rnd_net.rnd_error(params.rnd_target, pred, memory.database)
        return jnp.sum(err * w) / jnp.maximum(jnp.sum(w), 1.0)

    def one(carry, _):
        pred, st = carry
        grads = jax.grad(loss_fn)(pred)
        upd, st = opt.update(grads, st, pred)
        return (optax.apply_updates(pred, upd), st), None

    (pred, st), _ = jax.lax.scan(one, (memory.rnd_predictor, memory.rnd_opt), None,
                                 length=cfg.guidance.rnd_steps)
    return memory._replace(rnd_predictor=pred, rnd_opt=st)


def _safe_plan(wp):
    """(wp, bad): `wp` where every waypoint is finite, else a stop (all zeros: the car brakes and
    stays where it is, as the env does with a non-finite plan). A select: finite plans pass as they are."""
    ok = jnp.all(jnp.isfinite(wp))
    return jnp.where(ok, wp, jnp.zeros_like(wp)), ~ok


def _count_frame(memory: Memory, frame_ok) -> Memory:
    if memory.nonfinite_frames is None:
        return memory
    return memory._replace(nonfinite_frames=(memory.nonfinite_frames + (~frame_ok).astype(jnp.int32)))


def _keep_finite_context(mem0: Memory, memory: Memory, latents, strategy: str):
    """Non-finite context latents (the frame's encoding diverged) never enter the context: this
    call plans from the previous call's context (zeros before the first finite frame) and the
    cache keeps it. Returns (latents, memory, frame_ok); selects only, so finite frames pass as
    they are."""
    frame_ok = jnp.all(jnp.isfinite(latents))
    if mem0.context is None:  # no cache: nothing to fall back to but a blank context
        latents = jnp.where(frame_ok, latents, jnp.zeros_like(latents))
        return latents, memory._replace(context=latents), frame_ok
    prev = mem0.context[1] if strategy == "vanderer_nomad" else mem0.context
    latents = jnp.where(frame_ok, latents, prev)
    context = jax.tree.map(lambda a, b: jnp.where(frame_ok, a, b), memory.context, mem0.context)
    has = jnp.where(frame_ok, memory.has_context, mem0.has_context)
    return latents, memory._replace(context=context, has_context=has), frame_ok


def _check_step_inputs(cfg: Preset, frames, memory: Memory) -> None:
    """Static checks (dtype, shapes) at trace time: free under jit."""
    if not hasattr(frames, "dtype") or not hasattr(frames, "ndim"):
        raise ValueError(f"frames must be a uint8 array, got {type(frames).__name__}")
    if frames.ndim not in (3, 4):
        raise ValueError(f"frames must be (T+1, S, S, 3) context frames or (S, S, 3) the newest frame, "
                         f"got shape {tuple(frames.shape)}")
    validate_inputs(cfg, frames, memory, newest_only=frames.ndim == 3)


def _guided_step(params: GuidanceParams, cfg: Preset, frames, memory: Memory, key, env=None,
                 env_state=None, score_fn=None):
    g = cfg.guidance
    strategy = g.strategy
    if strategies.REGISTRY[strategy].reads_env and (env is None or env_state is None):
        raise ValueError(f"strategy {strategy!r} is a privileged diagnostic: pass env= and env_state=")
    _check_step_inputs(cfg, frames, memory)
    n = _num_candidates(cfg)
    k_chain, k_iter, k_final, k_wm, k_final_chain = jax.random.split(key, 5)
    dp = _denoiser_config(cfg)  # the policy whose noise is searched (ours, or NoMaD's)
    h_steps = dp.horizon

    if strategy == "nomad":
        frames, memory = context_frames_raw(frames, memory)
        c_t = policy.encode_context_nomad(params.nomad, cfg.nomad, frames)
        x_T = jax.random.normal(k_final, (n, cfg.nomad.horizon, 2))
        chain = jax.random.normal(k_chain, (cfg.nomad.num_diffusion_steps, n, cfg.nomad.horizon, 2))
        cands = nomad_noise_to_waypoints(params, cfg, c_t, x_T.reshape(n, -1), chain)
        # the first sample is executed; if it is not finite, the first finite one, else a stop
        row_ok = jnp.all(jnp.isfinite(cands.reshape(n, -1)), axis=1)
        first = jnp.argmax(row_ok).astype(jnp.int32)  # 0 when sample 0 is finite (or none is)
        wp, _ = _safe_plan(cands[first])
        info = StepInfo(novelty=jnp.full((n,), -jnp.inf), candidates=cands,
                        chosen=first, executed_novelty=jnp.array(jnp.nan),
                        guided=jnp.array(False), nonfinite=~jnp.all(row_ok),
                        spread=candidate_spread(cands), nonfinite_frame=jnp.array(False))
        memory = memory._replace(calls=memory.calls + 1)
        return wp, memory, info

    mem0 = memory
    if strategy == "vanderer_nomad":
        raw, m_raw = context_frames_raw(frames, memory._replace(context=memory.context[0]))
        latents, m_lat = context_latents(params, cfg, frames, memory._replace(context=memory.context[1]))
        memory = m_lat._replace(context=(m_raw.context, m_lat.context))
    else:
        latents, memory = context_latents(params, cfg, frames, memory)
    latents, memory, frame_ok = _keep_finite_context(mem0, memory, latents, strategy)
    memory = _count_frame(memory, frame_ok)
    if strategy == "vanderer_nomad":
        c_t = policy.encode_context_nomad(params.nomad, cfg.nomad, memory.context[0])
    else:
        c_t = policy.encode_context(params.policy, cfg.policy, latents) if strategy != "no_dp" else None
    # the current view is "visited" from now on (unless its latent is not finite)
    memory = _insert(memory, cfg, latents[-1], frame_ok)
    if strategy == "oracle_novelty":
        slot = memory.calls % g.visited_capacity
        memory = memory._replace(visited=memory.visited.at[slot].set(env_state.info["pose"][:2]),
                                 visited_valid=memory.visited_valid.at[slot].set(True))
    # The DDPM sampler's per-step noises, one chain per candidate slot (DDIM uses none).
    literal_ddpm = dp.sampler == "ddpm"
    chain = jax.random.normal(k_chain, (dp.num_diffusion_steps, n, h_steps, 2)) if literal_ddpm else None

    def propose(flat, chain_noise=None):
        if strategy == "no_dp":
            return actions_to_waypoints(cfg, flat)
        if chain_noise is None and literal_ddpm:
            chain_noise = chain[:, : flat.shape[0]]
        if strategy == "vanderer_nomad":
            return nomad_noise_to_waypoints(params, cfg, c_t, flat, chain_noise)
        return noise_to_waypoints(params, cfg, c_t, flat, chain_noise)

    def evaluate(waypoints, k):
        if score_fn is not None:  # an external score of the plans in place of imagine + VCM
            return jnp.asarray(score_fn(waypoints), jnp.float32)
        if strategy == "oracle_path":
            return unvisited_cells_crossed(env_state.info["coverage"],
                                           path_points(env_state.info["pose"], waypoints))
        if strategy == "oracle_novelty":
            ends = end_poses(env_state.info["pose"], waypoints)
            return geometric_novelty(ends[:, :2], memory.visited, memory.visited_valid)
        if strategy == "oracle_wm":
            ends = end_poses(env_state.info["pose"], waypoints)
            town = env_state.info["town"]
            rgb = jax.vmap(lambda p: env.render_pose(town, p))(ends)
            finals = encode_frames(params, cfg, rgb)
        elif g.score_views == "all" and strategy != "rnd":
            views = imagine_latents(params, cfg, latents, waypoints, k)  # (N, V, h, w, c)
            n_, v_ = views.shape[:2]
            nov = score_novelty(cfg, views.reshape(n_ * v_, *views.shape[2:]), memory).reshape(n_, v_)
            ok = jnp.all(jnp.isfinite(views.reshape(n_, -1)), axis=1)
            return jnp.where(ok, jnp.mean(nov, axis=1), jnp.nan)
        else:
            finals = imagine_final_latents(params, cfg, latents, waypoints, k)
        if strategy == "rnd":
            scores = rnd_net.rnd_error(params.rnd_target, memory.rnd_predictor, finals)
        else:
            scores = score_novelty(cfg, finals, memory)
        # A non-finite prediction makes its score NaN whatever the cost would say of it.
        ok = jnp.all(jnp.isfinite(finals.reshape(finals.shape[0], -1)), axis=1)
        return jnp.where(ok, scores, jnp.nan)

    base = cem.init(2 * h_steps)
    if strategy == "random":
        wp = propose(cem.sample(base, k_final, 1))
        safe, bad = _safe_plan(wp[0])
        info = StepInfo(novelty=jnp.full((n,), -jnp.inf), candidates=jnp.repeat(wp, n, 0),
                        chosen=jnp.zeros((), jnp.int32), executed_novelty=jnp.array(jnp.nan),
                        guided=jnp.array(False), nonfinite=bad | ~frame_ok,
                        spread=jnp.zeros(()), nonfinite_frame=~frame_ok)
        return safe, memory._replace(calls=memory.calls + 1), info

    if strategy in ("greedy", "rnd", "oracle_path"):
        flat = cem.sample(base, k_iter, n)
        cands = propose(flat)
        scores = evaluate(cands, k_wm)
        finite = jnp.isfinite(scores)
        nonfinite = jnp.any(jnp.isnan(scores))
        best = jnp.argmax(jnp.where(finite, scores, -jnp.inf)).astype(jnp.int32)
        any_finite = jnp.any(finite)
        chosen = jnp.where(any_finite, best, 0)
        if strategy == "rnd":
            memory = _train_rnd(params, cfg, memory)
        safe, bad = _safe_plan(cands[chosen])
        info = StepInfo(novelty=scores, candidates=cands, chosen=chosen,
                        executed_novelty=scores[chosen], guided=any_finite,
                        nonfinite=nonfinite | bad | ~frame_ok, spread=candidate_spread(cands),
                        nonfinite_frame=~frame_ok)
        return safe, memory._replace(calls=memory.calls + 1), info

    # --- persistent-distribution strategies: vanderer, vanderer_nomad, no_frm, no_dp, grad
    state = memory.cem

    if strategy == "grad":
        def objective(mean, k):
            cands = propose(mean[None])
            finals = imagine_final_latents(params, cfg, latents, cands, k)
            return soft_novelty(cfg, finals, memory)[0]

        def ascend(carry, k):
            mean, _ = carry
            val, grad = jax.value_and_grad(objective)(mean, k)
            ok = jnp.isfinite(val) & jnp.all(jnp.isfinite(grad))
            mean = jnp.where(ok, mean + g.grad_lr * grad, mean)
            return (mean, ok), val

        (mean, ok), vals = jax.lax.scan(ascend, (state.mean, jnp.array(True)),
                                        jax.random.split(k_iter, g.grad_steps))
        guided = ok & jnp.any(memory.valid)
        new_state = state._replace(mean=jnp.where(guided, mean, state.mean))
        cands = propose(cem.sample(new_state, k_wm, n))
        scores = jnp.full((n,), -jnp.inf)
        nonfinite = ~ok
        iter_info = (scores, cands, guided, nonfinite)
        state = new_state
    else:
        def cem_iter(st, k):
            k_s, k_e = jax.random.split(k)
            flat = cem.sample(st, k_s, n)
            cands = propose(flat)
            # The variance gate (the paper: guidance only when the candidates differ enough) is a
            # real branch: a run that is not vmapped skips the world model and the matching when
            # the gate is shut (under vmap lax.cond runs both branches and selects).
            spread_ok = candidate_spread(cands) >= g.variance_threshold
            scores = jax.lax.cond(spread_ok, lambda: evaluate(cands, k_e),
                                  lambda: jnp.full((n,), -jnp.inf, jnp.float32))
            nonfinite = jnp.any(jnp.isnan(scores))
            known = jnp.any(jnp.isfinite(scores))  # +inf everywhere = empty database
            guided = known & ~nonfinite & spread_ok
            upd = cem.update(st, flat, scores, g.top_r, g.min_std)
            st = jax.tree.map(lambda a, b: jnp.where(guided, a, b), upd, st)
            return st, (scores, cands, guided, nonfinite)

        state, hist = jax.lax.scan(cem_iter, state, jax.random.split(k_iter, g.cem_iters))
        scores, cands = hist[0][-1], hist[1][-1]
        guided, nonfinite = jnp.any(hist[2]), jnp.any(hist[3])
        iter_info = (scores, cands, guided, nonfinite)

    scores, cands, guided, nonfinite = iter_info
    final_flat = cem.sample(state, k_final, 1)
    # The executed noise goes through the candidates' map: under DDIM that is x_T -> plan, so the
    # refitted distribution decides the plan. The literal DDPM sampler gives it a fresh chain.
    final_chain = (jax.random.normal(k_final_chain, (dp.num_diffusion_steps, 1, h_steps, 2))
                   if literal_ddpm else None)
    wp = propose(final_flat, final_chain)
    executed_novelty = jnp.array(jnp.nan)
    if g.score_executed and strategy != "grad":
        executed_novelty = evaluate(wp, jax.random.fold_in(k_wm, 1))[0]
    calls = memory.calls + 1
    reset = (calls % g.reset_period) == 0
    state = jax.tree.map(lambda a, b: jnp.where(reset, a, b), cem.reset(state), state)
    safe, bad = _safe_plan(wp[0])
    info = StepInfo(novelty=scores, candidates=cands, chosen=jnp.array(-1, jnp.int32),
                    executed_novelty=executed_novelty, guided=guided,
                    nonfinite=nonfinite | bad | ~frame_ok, spread=candidate_spread(cands),
                    nonfinite_frame=~frame_ok)
    return safe, memory._replace(cem=state, calls=calls), info


guided_step = jax.jit(_guided_step, static_argnames=("cfg", "env"))
guided_step.__doc__ = """guided_step(params, cfg, frames, memory, key) -> (waypoints (H, 2), memory, info)

frames: (T+1, S, S, 3) uint8, oldest first, the current frame last (all encoded), or (S, S, 3)
uint8, the newest frame only (only it is encoded; the older context latents come from
`memory.context`, which every call updates). Jitted; `cfg` is static. Batch environments with
`make_guided_step(cfg, batched=True)` (a vmap over frames, memory and key).
"""


def make_guided_step(cfg: Preset, donate: bool = False, batched: bool = False, env=None,
                     score_fn=None):
    """A jitted step specialised to `cfg`: `step(params, frames, memory, key, env_state=None)`.

    `frames` as for `guided_step`: (T+1, S, S, 3) context frames, or (S, S, 3) the newest frame
    only (latent cache in `memory.context`; each form compiles once).

    `donate=True` lets XLA reuse the memory's buffers in place (the caller must not reuse the
    memory it passed in). `batched=True` vmaps over a leading environment axis of frames, memory,
    key and env_state (params shared). `env` is needed by the oracle strategies only.

    `score_fn(waypoints (N, H, 2)) -> (N,)`, if given, scores the candidate plans (higher =
    better) in place of the world model and the VCM (a synthetic or external objective; it is
    what tests use to check that a score moves the executed plan).
    """

    def guided_step(params, frames, memory, key, env_state=None):
        return _guided_step(params, cfg, frames, memory, key, env=env, env_state=env_state,
                            score_fn=score_fn)

    fn = guided_step
    if batched:
        vfn = jax.vmap(fn, in_axes=(None, 0, 0, 0, 0))

        def batched_guided_step(params, frames, memory, key, env_state=None):
            return vfn(params, frames, memory, key, env_state)

        fn = batched_guided_step

    return jax.jit(fn, donate_argnums=(2,) if donate else ())


def needs_env(cfg: Preset) -> bool:
    return strategies.REGISTRY[cfg.guidance.strategy].reads_env


def validate_inputs(cfg: Preset, frames, memory: Memory | None = None, newest_only: bool = False) -> None:
    """Shape checks at the public boundary (outside jit), with messages that say what was expected.

    `newest_only=True` checks the latent-cache form: (..., S, S, 3), the newest frame only.
    """
    s = cfg.vae.image_size
    t1 = cfg.nomad.context_frames if cfg.guidance.strategy == "nomad" else cfg.policy.context_frames
    shape = tuple(frames.shape)
    if newest_only:
        if shape[-3:] != (s, s, 3):
            raise ValueError(f"frames must have shape (..., {s}, {s}, 3) (the newest frame, uint8 RGB), "
                             f"got {shape}")
    elif shape[-4:] != (t1, s, s, 3):
        raise ValueError(f"frames must have shape (..., {t1}, {s}, {s}, 3) (context frames, oldest first, "
                         f"uint8 RGB), got {shape}")
    if frames.dtype != jnp.uint8:
        raise ValueError(f"frames must be uint8 RGB (0-255), got dtype {frames.dtype}: a float, int or bool "
                         "frame would be read on another scale")
    if memory is not None:
        want = (cfg.guidance.db_capacity, *cfg.vae.latent_shape)
        if tuple(memory.database.shape[-4:]) != want or tuple(memory.valid.shape[-1:]) != want[:1]:
            raise ValueError(f"memory.database must have shape (..., {want}) (GuidanceConfig.db_capacity="
                             f"{cfg.guidance.db_capacity}), got {tuple(memory.database.shape)}; "
                             "build it with init_memory(params, cfg) for this config")
