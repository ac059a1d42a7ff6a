"""The guided step's shared pieces: its pytrees (params, memory, per-call info), the building
blocks every strategy composes (encode the context, propose candidates from noise, imagine their
futures, score their novelty, insert into the database) and the input checks.

Each block is a pure function of arrays and the static config; `benchmarks/guidance_latency.py`
times them one by one. The strategies' steps (`vanderer.py`, `baselines.py`, `gradient.py`) are
written in terms of them.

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

from vanderer_jax import cem, matching, policy, strategies, world_model
from vanderer_jax.config import Preset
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
    """Everything a guided step carries to the next one. Fixed shapes.

    The fields every strategy shares come first; `own` is the strategy's own state, set by its
    `init_memory` (DP-RND: `baselines.RNDState`; oracle_novelty: `scores.Visited`; None for the rest)."""

    database: jax.Array  # (M, h, w, c) past latents (db_policy "thin": oldest first; "ring": ring buffer)
    valid: jax.Array  # (M,) bool
    insert_at: jax.Array  # () int32, next slot
    cem: cem.CEMState  # noise (or action) distribution, (2H,)
    calls: jax.Array  # () int32, policy calls so far
    # Latent cache: the context window of the last call, oldest first, the current view last.
    # (T+1, h, w, c) float32 VAE latents; nomad: (T+1, S, S, 3) uint8 raw frames;
    # vanderer_nomad: the pair (raw frames, latents).
    context: Any = None
    has_context: Any = None  # () bool: `context` holds real frames (False until the first call)
    db_stride: Any = None  # set by init_memory; () int32: calls between database inserts now (doubles at each thinning)
    # () int32: calls whose frame latents were not finite (kept out of the context and database)
    nonfinite_frames: Any = None
    own: Any = None  # the strategy's own state (see above)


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


def _denoiser_config(cfg: Preset):
    """The config of the diffusion policy whose noise the strategy searches over."""
    spec = strategies.REGISTRY[cfg.guidance.strategy]
    if spec.proposal != "nomad":
        return cfg.policy
    n, p = cfg.nomad, cfg.policy
    if "world_model" not in spec.nets:  # NoMaD alone: no world model to agree with
        return n
    # the world model is trained on our policy's horizon and context window
    # (and both nets see the same frames)
    mine, theirs = (p.horizon, p.context_frames, cfg.vae.image_size), (n.horizon, n.context_frames, n.image_size)
    if mine != theirs:
        raise ValueError(f"strategy {cfg.guidance.strategy!r} needs nomad's (horizon, context_frames, image_size) "
                         f"to equal (policy.horizon, policy.context_frames, vae.image_size): {theirs} vs {mine}")
    return n


def latent_context(cfg: Preset) -> jax.Array:
    """An empty latent cache: (T+1, h, w, c) zeros."""
    return jnp.zeros((cfg.policy.context_frames, *cfg.vae.latent_shape), jnp.float32)


def frame_context(cfg: Preset) -> jax.Array:
    """An empty raw-frame cache for NoMaD's policy: (T+1, S, S, 3) uint8 zeros."""
    s = cfg.nomad.image_size
    return jnp.zeros((cfg.nomad.context_frames, s, s, 3), jnp.uint8)


def base_memory(cfg: Preset, context=None, own=None) -> Memory:
    """The memory every strategy starts from: an empty database, an N(0, I) distribution, zero
    calls, an empty cache (`context`, default the latent one) and the strategy's `own` state.
    Each strategy's `init_memory` (`strategies.Strategy.init_memory`) builds on it."""
    g = cfg.guidance
    latent_shape = cfg.vae.latent_shape
    return Memory(
        database=jnp.zeros((g.db_capacity, *latent_shape), jnp.float32),
        valid=jnp.zeros((g.db_capacity,), bool),
        insert_at=jnp.zeros((), jnp.int32),
        cem=cem.init(2 * _denoiser_config(cfg).horizon),
        calls=jnp.zeros((), jnp.int32),
        context=latent_context(cfg) if context is None else context,
        has_context=jnp.zeros((), bool),
        db_stride=jnp.asarray(g.db_stride, jnp.int32),
        nonfinite_frames=jnp.zeros((), jnp.int32),
        own=own,
    )


def init_memory(params: GuidanceParams, cfg: Preset) -> Memory:
    """The default `init_memory` of a strategy: the shared memory with the latent cache."""
    return base_memory(cfg)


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
    """VCM novelty of (N, h, w, c) against the database: (N,), +inf where nothing is known.
    `cost` overrides `cfg.guidance.cost` (the w/o FRM ablation scores with "aligned_l2")."""
    g = cfg.guidance
    h, w, _ = cfg.vae.latent_shape
    cost = cost or g.cost
    desc = functools.partial(matching.descriptors_for_cost, cost=cost, descriptor=g.descriptor)
    return matching.novelty(desc(final_latents), desc(memory.database), memory.valid, g.top_k(h * w),
                            cost=cost, stride=g.match_stride, pair_batch=g.pair_batch, kernel=g.matching_kernel)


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
# pieces of every step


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


def _safe_plan(wp):
    """(wp, bad): `wp` where every waypoint is finite, else a stop (all zeros: the car brakes and
    stays where it is, as the env does with a non-finite plan). A select: finite plans pass as they are."""
    ok = jnp.all(jnp.isfinite(wp))
    return jnp.where(ok, wp, jnp.zeros_like(wp)), ~ok


def _count_frame(memory: Memory, frame_ok) -> Memory:
    if memory.nonfinite_frames is None:
        return memory
    return memory._replace(nonfinite_frames=(memory.nonfinite_frames + (~frame_ok).astype(jnp.int32)))


def _keep_finite_context(mem0: Memory, memory: Memory, latents):
    """Non-finite context latents (the frame's encoding diverged) never enter the context: this
    call plans from the previous call's context (zeros before the first finite frame) and the
    cache keeps it. Returns (latents, memory, frame_ok); selects only, so finite frames pass as
    they are."""
    frame_ok = jnp.all(jnp.isfinite(latents))
    if mem0.context is None:  # no cache: nothing to fall back to but a blank context
        latents = jnp.where(frame_ok, latents, jnp.zeros_like(latents))
        return latents, memory._replace(context=latents), frame_ok
    prev = mem0.context[1] if isinstance(mem0.context, tuple) else mem0.context  # (frames, latents)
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


class StepKeys(NamedTuple):
    """One call's random keys, split the same way for every strategy."""

    chain: jax.Array  # the DDPM sampler's per-step noises of the candidates
    iterate: jax.Array  # candidate noises (CEM iterations, best-of-N, gradient steps)
    final: jax.Array  # the executed noise
    imagine: jax.Array  # world-model rollouts
    final_chain: jax.Array  # the DDPM chain of the executed noise


def step_keys(key) -> StepKeys:
    return StepKeys(*jax.random.split(key, 5))


class Prepared(NamedTuple):
    """What every strategy that plans from the context (all but the NoMaD baseline) starts from."""

    latents: jax.Array  # (T+1, h, w, c) context latents, the current view last
    c_t: Any  # the denoiser's context encoding (None for Gaussian action candidates)
    frame_ok: jax.Array  # () bool: the newest frame's latent was finite
    memory: Memory  # context cached, the current view inserted into the database


def prepare(params: GuidanceParams, cfg: Preset, frames, memory: Memory) -> Prepared:
    """Encode the context (newest frame only, or all), keep a non-finite frame out, encode the
    denoiser's context and insert the current view into the database (it is "visited" from now on)."""
    proposal = strategies.REGISTRY[cfg.guidance.strategy].proposal
    mem0 = memory
    if proposal == "nomad":  # NoMaD's policy reads raw frames, the world model and VCM latents
        raw, m_raw = context_frames_raw(frames, memory._replace(context=memory.context[0]))
        latents, m_lat = context_latents(params, cfg, frames, memory._replace(context=memory.context[1]))
        memory = m_lat._replace(context=(m_raw.context, m_lat.context))
    else:
        latents, memory = context_latents(params, cfg, frames, memory)
    latents, memory, frame_ok = _keep_finite_context(mem0, memory, latents)
    memory = _count_frame(memory, frame_ok)
    if proposal == "nomad":
        c_t = policy.encode_context_nomad(params.nomad, cfg.nomad, memory.context[0])
    elif proposal == "policy":
        c_t = policy.encode_context(params.policy, cfg.policy, latents)
    else:
        c_t = None
    return Prepared(latents, c_t, frame_ok, _insert(memory, cfg, latents[-1], frame_ok))


def make_proposer(params: GuidanceParams, cfg: Preset, c_t, key_chain, n: int):
    """`propose(flat (M, 2H), chain_noise=None) -> (M, H, 2)` waypoints: the strategy's map from
    noise (or actions) to plans. The literal DDPM sampler draws one chain of per-step noises per
    candidate slot from `key_chain`; a call with M < n candidates uses the first M (DDIM uses none)."""
    proposal = strategies.REGISTRY[cfg.guidance.strategy].proposal
    dp = _denoiser_config(cfg)
    literal_ddpm = dp.sampler == "ddpm"
    chain = jax.random.normal(key_chain, (dp.num_diffusion_steps, n, dp.horizon, 2)) if literal_ddpm else None

    def propose(flat, chain_noise=None):
        if proposal == "actions":
            return actions_to_waypoints(cfg, flat)
        if chain_noise is None and literal_ddpm:
            chain_noise = chain[:, : flat.shape[0]]
        if proposal == "nomad":
            return nomad_noise_to_waypoints(params, cfg, c_t, flat, chain_noise)
        return noise_to_waypoints(params, cfg, c_t, flat, chain_noise)

    return propose


def executed_chain(cfg: Preset, key_final_chain):
    """The executed noise's own DDPM chain (None under DDIM, where x_T alone decides the plan)."""
    dp = _denoiser_config(cfg)
    if dp.sampler != "ddpm":
        return None
    return jax.random.normal(key_final_chain, (dp.num_diffusion_steps, 1, dp.horizon, 2))


def validate_inputs(cfg: Preset, frames, memory: Memory | None = None, newest_only: bool = False) -> None:
    """Shape checks at the public boundary (outside jit), with messages that say what was expected.

    `newest_only=True` checks the latent-cache form: (..., S, S, 3), the newest frame only.
    """
    s = cfg.vae.image_size
    t1 = _denoiser_config(cfg).context_frames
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
