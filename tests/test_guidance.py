"""guided_step: every strategy runs, is deterministic, vmaps, survives NaNs, keeps fixed shapes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import cem, guidance, policy, pretrained
from vanderer_jax.config import get_preset

TINY = get_preset("tiny")


@pytest.fixture(scope="module")
def params():
    return pretrained.random_params(TINY, jax.random.key(0))


def _frames(key, cfg=TINY, batch=()):
    s = cfg.vae.image_size
    return jax.random.randint(key, (*batch, cfg.policy.context_frames, s, s, 3), 0, 256).astype(jnp.uint8)


def _run(params, cfg, calls, key):
    step = guidance.make_guided_step(cfg)
    memory = guidance.init_memory(params, cfg)
    outs = []
    for i in range(calls):
        k_f, k_s = jax.random.split(jax.random.fold_in(key, i))
        wp, memory, info = step(params, _frames(k_f, cfg), memory, k_s)
        outs.append((wp, info))
    return outs, memory


@pytest.mark.parametrize("strategy", ["vanderer", "greedy", "random", "rnd", "no_frm", "no_dp",
                                      "nomad", "grad", "vanderer_nomad"])
def test_every_strategy_runs(params, strategy):
    cfg = TINY.replace(guidance={"strategy": strategy, "variance_threshold": 0.0})
    outs, memory = _run(params, cfg, 3, jax.random.key(1))
    h = cfg.policy.horizon
    for wp, info in outs:
        assert wp.shape == (h, 2)
        assert bool(jnp.all(jnp.isfinite(wp)))
        assert info.candidates.shape[1:] == (h, 2)
    assert int(memory.calls) == 3


def test_same_key_same_output(params):
    cfg = TINY.replace(guidance={"variance_threshold": 0.0})
    a, ma = _run(params, cfg, 3, jax.random.key(7))
    b, mb = _run(params, cfg, 3, jax.random.key(7))
    for (wa, ia), (wb, ib) in zip(a, b):
        np.testing.assert_array_equal(np.asarray(wa), np.asarray(wb))
        np.testing.assert_array_equal(np.asarray(ia.novelty), np.asarray(ib.novelty))
    np.testing.assert_array_equal(np.asarray(ma.cem.mean), np.asarray(mb.cem.mean))


def test_guidance_moves_the_distribution(params):
    """With a database and spread candidates, CEM must change the noise mean."""
    cfg = TINY.replace(guidance={"variance_threshold": 0.0, "reset_period": 100})
    outs, memory = _run(params, cfg, 3, jax.random.key(3))
    assert any(bool(info.guided) for _, info in outs)
    assert float(jnp.abs(memory.cem.mean).sum()) > 0


def test_vmap_over_environments_equals_single_runs(params):
    cfg = TINY.replace(guidance={"variance_threshold": 0.0})
    single = guidance.make_guided_step(cfg)
    batched = guidance.make_guided_step(cfg, batched=True)
    frames = _frames(jax.random.key(2), batch=(2,))
    keys = jax.random.split(jax.random.key(4), 2)
    mem = guidance.init_memory(params, cfg)
    mem2 = jax.tree.map(lambda x: jnp.stack([x, x]), mem)
    wb, mb, ib = batched(params, frames, mem2, keys)
    for e in range(2):
        w, m, i = single(params, frames[e], mem, keys[e])
        # metres; float32 noise of the batched vs single program (vmap reorders reductions)
        np.testing.assert_allclose(np.asarray(wb[e]), np.asarray(w), rtol=1e-4, atol=1e-3)
        np.testing.assert_allclose(np.asarray(ib.novelty[e]), np.asarray(i.novelty), rtol=1e-5, atol=1e-5)


def test_nonfinite_world_model_falls_back(params):
    cfg = TINY.replace(guidance={"variance_threshold": 0.0})
    bad = params._replace(world_model=jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), params.world_model))
    step = guidance.make_guided_step(cfg)
    memory = guidance.init_memory(bad, cfg)
    wp, memory, info = step(bad, _frames(jax.random.key(0)), memory, jax.random.key(1))
    assert bool(info.nonfinite)
    assert not bool(info.guided)
    assert bool(jnp.all(jnp.isfinite(wp)))
    np.testing.assert_array_equal(np.asarray(memory.cem.mean), 0.0)


def test_database_ring_buffer_keeps_its_shape_and_compiles_once(params):
    cfg = TINY.replace(guidance={"db_capacity": 3, "db_stride": 1, "strategy": "greedy", "db_policy": "ring"})
    step = guidance.make_guided_step(cfg)
    memory = guidance.init_memory(params, cfg)
    shape = memory.database.shape
    for i in range(5):
        _, memory, _ = step(params, _frames(jax.random.key(i)), memory, jax.random.key(i))
        assert memory.database.shape == shape
    assert int(memory.valid.sum()) == 3
    assert int(memory.insert_at) == 5 % 3
    assert step._cache_size() == 1


def test_thinning_database_spans_the_whole_run(params):
    """db_policy "thin": a database of 4 entries, stride 1, over 11 calls holds the views of calls
    0, 4, 8 (thinned twice: stride 1 -> 2 -> 4), oldest first, whatever the run's length."""
    cfg = TINY.replace(guidance={"db_capacity": 4, "db_stride": 1, "strategy": "greedy"})
    assert cfg.guidance.db_policy == "thin"
    step = guidance.make_guided_step(cfg)
    memory = guidance.init_memory(params, cfg)
    views = []
    for i in range(11):
        frames = _frames(jax.random.key(100 + i))
        views.append(guidance.encode_frames(params, cfg, frames)[-1])
        _, memory, _ = step(params, frames, memory, jax.random.key(i))
    assert step._cache_size() == 1
    assert int(memory.db_stride) == 4 and int(memory.insert_at) == 3
    np.testing.assert_array_equal(np.asarray(memory.valid), [True, True, True, False])
    for slot, call in enumerate((0, 4, 8)):
        np.testing.assert_allclose(np.asarray(memory.database[slot]), np.asarray(views[call]), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="even"):
        TINY.replace(guidance={"db_capacity": 3})


def test_db_stride_subsamples(params):
    cfg = TINY.replace(guidance={"db_capacity": 8, "db_stride": 2, "strategy": "greedy"})
    _, memory = _run(params, cfg, 5, jax.random.key(0))
    assert int(memory.valid.sum()) == 3  # calls 0, 2, 4


def test_validate_inputs():
    with pytest.raises(ValueError, match="frames must have shape"):
        guidance.validate_inputs(TINY, jnp.zeros((3, 32, 32, 3), jnp.uint8))
    with pytest.raises(ValueError, match="uint8"):
        guidance.validate_inputs(TINY, jnp.zeros((4, 32, 32, 3), jnp.float32))


def test_bad_config_values():
    with pytest.raises(ValueError, match="top_r"):
        TINY.replace(guidance={"top_r": 10})
    with pytest.raises(ValueError, match="strategy"):
        TINY.replace(guidance={"strategy": "nope"})
    with pytest.raises(ValueError, match="divisible"):
        TINY.replace(policy={"horizon": 7})


def _window_runs(params, cfg, calls, key):
    """The same frames and keys two ways: all T+1 context frames re-encoded every call (a sliding
    window padded with the first frame), and the newest frame only (latent cache in memory)."""
    full = guidance.make_guided_step(cfg)
    cached = guidance.make_guided_step(cfg)
    m_full = guidance.init_memory(params, cfg)
    m_cached = guidance.init_memory(params, cfg)
    s = cfg.vae.image_size
    window = None
    outs = []
    for i in range(calls):
        k_f, k_s = jax.random.split(jax.random.fold_in(key, i))
        rgb = jax.random.randint(k_f, (s, s, 3), 0, 256).astype(jnp.uint8)
        window = (jnp.repeat(rgb[None], cfg.policy.context_frames, 0) if window is None
                  else jnp.concatenate([window[1:], rgb[None]], 0))
        wf, m_full, i_f = full(params, window, m_full, k_s)
        wc, m_cached, i_c = cached(params, rgb, m_cached, k_s)
        outs.append((wf, i_f, wc, i_c, window))
    return outs, m_full, m_cached


@pytest.mark.parametrize("strategy", ["vanderer", "greedy"])
def test_latent_cache_matches_reencoding(params, strategy):
    """Encoding only the newest frame and carrying the context latents in memory gives the same
    plans (same key -> same chosen waypoints) as re-encoding the whole window every call."""
    cfg = TINY.replace(guidance={"strategy": strategy, "variance_threshold": 0.0, "db_stride": 1})
    outs, m_full, m_cached = _window_runs(params, cfg, 4, jax.random.key(11))
    for wf, i_f, wc, i_c, window in outs:
        np.testing.assert_allclose(np.asarray(wc), np.asarray(wf), rtol=1e-4, atol=5e-3)
        np.testing.assert_array_equal(np.asarray(i_c.chosen), np.asarray(i_f.chosen))
        # candidates (metres) come from CEM means fed by novelty values; encoding 1 vs 4 frames
        # differs at ~1e-6 in the latents, which CEM carries into the next calls' noise means
        np.testing.assert_allclose(np.asarray(i_c.candidates), np.asarray(i_f.candidates), rtol=1e-3, atol=2e-3)
    # the cache holds the latents of the last window, as encoding it afresh gives
    want = guidance.encode_frames(params, cfg, outs[-1][4])
    np.testing.assert_allclose(np.asarray(m_cached.context), np.asarray(want), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(m_cached.database), np.asarray(m_full.database), rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(np.asarray(m_cached.valid), np.asarray(m_full.valid))
    np.testing.assert_allclose(np.asarray(m_cached.cem.mean), np.asarray(m_full.cem.mean), rtol=1e-4, atol=1e-4)


def test_latent_cache_nomad_keeps_raw_frames(params):
    cfg = TINY.replace(guidance={"strategy": "nomad"})
    outs, _, m_cached = _window_runs(params, cfg, 2, jax.random.key(12))
    for wf, _, wc, _, _ in outs:
        np.testing.assert_allclose(np.asarray(wc), np.asarray(wf), rtol=1e-4, atol=1e-3)
    assert m_cached.context.dtype == jnp.uint8
    np.testing.assert_array_equal(np.asarray(m_cached.context), np.asarray(outs[-1][4]))


def test_vanderer_nomad_searches_nomads_noise(params):
    """vanderer_nomad's candidates are the NoMaD policy's denoising of the CEM's noises (not our
    policy's): re-derived here from the step's key schedule for the first call (CEM at N(0, I));
    and its latent cache carries both NoMaD's raw frames and the VAE latents."""
    cfg = TINY.replace(guidance={"strategy": "vanderer_nomad", "variance_threshold": 0.0, "cem_iters": 1})
    frames = _frames(jax.random.key(5), cfg)
    key = jax.random.key(6)
    memory = guidance.init_memory(params, cfg)
    _, memory, info = guidance.make_guided_step(cfg)(params, frames, memory, key)
    k_chain, k_iter, *_ = jax.random.split(key, 5)
    k_s, _ = jax.random.split(jax.random.split(k_iter, 1)[0])
    n, h, steps = cfg.guidance.num_candidates, cfg.nomad.horizon, cfg.nomad.num_diffusion_steps
    flat = cem.sample(cem.init(2 * h), k_s, n)
    chain = jax.random.normal(k_chain, (steps, n, h, 2))
    c_t = policy.encode_context_nomad(params.nomad, cfg.nomad, frames)
    want = guidance.nomad_noise_to_waypoints(params, cfg, c_t, flat, chain)
    np.testing.assert_allclose(np.asarray(info.candidates), np.asarray(want), rtol=1e-5, atol=1e-5)
    ours = guidance.noise_to_waypoints(params, cfg, policy.encode_context(
        params.policy, cfg.policy, guidance.encode_frames(params, cfg, frames)), flat, chain)
    assert float(jnp.max(jnp.abs(ours - want))) > 1e-3  # the test can tell the two policies apart
    assert bool(jnp.all(jnp.isfinite(info.novelty)))  # the database held the current view

    outs, _, m_cached = _window_runs(params, cfg, 3, jax.random.key(13))
    for wf, _, wc, _, _ in outs:
        np.testing.assert_allclose(np.asarray(wc), np.asarray(wf), rtol=1e-4, atol=1e-3)
    raw, lat = m_cached.context
    np.testing.assert_array_equal(np.asarray(raw), np.asarray(outs[-1][4]))
    np.testing.assert_allclose(np.asarray(lat), np.asarray(guidance.encode_frames(params, cfg, outs[-1][4])),
                               rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="vanderer_nomad"):
        guidance.init_memory(params, cfg.replace(nomad={"context_frames": 3}))


def test_no_recompiles_across_calls_and_memory_is_donated(params):
    cfg = TINY.replace(guidance={"variance_threshold": 0.0})
    step = guidance.make_guided_step(cfg, donate=True)
    memory = guidance.init_memory(params, cfg)
    s = cfg.vae.image_size
    frames = [jax.random.randint(jax.random.key(i), (s, s, 3), 0, 256).astype(jnp.uint8) for i in range(3)]
    keys = list(jax.random.split(jax.random.key(0), 3))
    for i in range(3):
        old = memory
        _, memory, _ = step(params, frames[i], memory, keys[i])
        assert old.database.is_deleted()  # donated: the ring buffer is updated in place
        assert step._cache_size() == 1  # the fresh memory and the returned one share one compile
    assert bool(memory.has_context)


def test_newest_frame_needs_the_cache(params):
    mem = guidance.init_memory(params, TINY)._replace(context=None)
    with pytest.raises(ValueError, match="latent cache"):
        guidance.guided_step(params, TINY, _frames(jax.random.key(0))[0], mem, jax.random.key(0))
    guidance.validate_inputs(TINY, jnp.zeros((32, 32, 3), jnp.uint8), newest_only=True)
    with pytest.raises(ValueError, match="newest frame"):
        guidance.validate_inputs(TINY, jnp.zeros((4, 32, 32, 1), jnp.uint8), newest_only=True)
