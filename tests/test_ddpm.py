"""ddpm against an independent float64 numpy derivation (and diffusers, when importable)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import ddpm


# ---------------------------------------------------------------- numpy reference (float64)
def ref_betas(T, kind):
    if kind == "squaredcos_cap_v2":
        f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
        return np.array([min(1 - f((i + 1) / T) / f(i / T), 0.999) for i in range(T)])
    return np.linspace(1e-4, 0.02, T)


def ref_posterior(T, kind):
    """Posterior q(x_{t-1} | x_t, x0) from Bayes' rule: coefficients of x0, x_t and the std."""
    b = ref_betas(T, kind)
    a = 1 - b
    ab = np.cumprod(a)
    ab_prev = np.concatenate([[1.0], ab[:-1]])
    c0 = np.sqrt(ab_prev) * b / (1 - ab)
    ct = np.sqrt(a) * (1 - ab_prev) / (1 - ab)
    var = np.maximum((1 - ab_prev) / (1 - ab) * b, 1e-20)
    return b, ab, c0, ct, np.sqrt(var)


def ref_step(T, kind, eps, t, x, z, clip=True):
    _, ab, c0, ct, sd = ref_posterior(T, kind)
    x0 = (x - np.sqrt(1 - ab[t]) * eps) / np.sqrt(ab[t])
    if clip:
        x0 = np.clip(x0, -1, 1)
    out = c0[t] * x0 + ct[t] * x
    return out + (sd[t] * z if t > 0 else 0.0)


def _rand(seed, shape, scale=1.0):
    return (np.random.default_rng(seed).standard_normal(shape) * scale).astype(np.float32)


# ---------------------------------------------------------------- schedule values
def test_cosine_schedule_values():
    s = ddpm.make_schedule(10, "squaredcos_cap_v2")
    assert all(v.dtype == jnp.float32 and v.shape == (10,) for v in s)
    assert s.num_train_timesteps == 10
    np.testing.assert_allclose(s.betas[9], 0.999, rtol=1e-7)
    np.testing.assert_allclose(s.alphas_cumprod[9], 2.41e-5, rtol=2e-3)
    assert float(s.alphas_cumprod_prev[0]) == 1.0
    b, ab, c0, ct, sd = ref_posterior(10, "squaredcos_cap_v2")
    np.testing.assert_allclose(s.betas, b, rtol=1e-6)
    # 1 - float32(0.999) = 1.0000467e-3: float32 (like torch) carries a 1.3e-5 relative shift
    np.testing.assert_allclose(s.alphas_cumprod, ab, rtol=3e-5)
    np.testing.assert_allclose(s.posterior_x0_coef, c0, rtol=1e-5)
    np.testing.assert_allclose(s.posterior_xt_coef, ct, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(s.posterior_std[1:], sd[1:], rtol=1e-5)
    # the numbers quoted in REFERENCES.md
    got = lambda t: (s.posterior_x0_coef[t], s.posterior_xt_coef[t], s.posterior_std[t])  # noqa: E731
    np.testing.assert_allclose(got(9), (0.1551, 0.0309, 0.9874), atol=1e-4)
    np.testing.assert_allclose(got(1), (0.7348, 0.2649, 0.1442), atol=1e-4)


def test_linear_schedule_values():
    s = ddpm.make_schedule(1000, "linear")
    b, ab, c0, ct, sd = ref_posterior(1000, "linear")
    np.testing.assert_allclose(np.asarray(s.betas)[[0, -1]], [1e-4, 0.02], rtol=1e-6)
    np.testing.assert_allclose(s.betas, b, rtol=1e-5)
    np.testing.assert_allclose(s.alphas_cumprod, ab, rtol=2e-4)  # float32 cumprod over 1000 terms
    np.testing.assert_allclose(s.alphas_cumprod[-1], 4.04e-5, rtol=1e-2)
    np.testing.assert_allclose(s.posterior_x0_coef, c0, rtol=1e-3)
    np.testing.assert_allclose(s.posterior_std[1:], sd[1:], rtol=1e-3)


def test_bad_schedule_name():
    with pytest.raises(ValueError, match="beta_schedule"):
        ddpm.make_schedule(10, "cosine")
    with pytest.raises(ValueError, match="num_train_timesteps"):
        ddpm.make_schedule(0)


# ---------------------------------------------------------------- forward / step
def test_add_noise_and_predict_x0_roundtrip():
    s = ddpm.make_schedule(10)
    x0 = _rand(0, (5, 8, 2), 0.5)
    n = _rand(1, (5, 8, 2))
    t = np.array([0, 3, 5, 7, 9], np.int32)
    xt = ddpm.add_noise(s, x0, n, t)
    _, ab, *_ = ref_posterior(10, "squaredcos_cap_v2")
    ref = np.sqrt(ab[t])[:, None, None] * x0 + np.sqrt(1 - ab[t])[:, None, None] * n
    np.testing.assert_allclose(xt, ref, atol=1e-6)
    back = ddpm.predict_x0(s, n, t, xt, clip_sample=False)
    np.testing.assert_allclose(back, x0, atol=1e-3)  # t = 9 amplifies rounding 1/sqrt(ab) ~ 204x
    with pytest.raises(ValueError, match="timesteps"):
        ddpm.add_noise(s, x0, n, t[:3])


@pytest.mark.parametrize("t", range(10))
def test_step_matches_numpy_every_t(t):
    s = ddpm.make_schedule(10)
    x, eps, z = _rand(10 + t, (64, 8, 2), 1.5), _rand(20 + t, (64, 8, 2)), _rand(30 + t, (64, 8, 2))
    got = np.asarray(jax.jit(ddpm.step, static_argnames="clip_sample")(s, eps, t, x, z))
    want = ref_step(10, "squaredcos_cap_v2", eps.astype(np.float64), t, x.astype(np.float64), z)
    np.testing.assert_allclose(got, want, atol=2e-6, rtol=2e-6)
    got_nc = np.asarray(ddpm.step(s, eps, t, x, z, clip_sample=False))
    want_nc = ref_step(10, "squaredcos_cap_v2", eps.astype(np.float64), t, x.astype(np.float64), z, clip=False)
    # unclipped x0 at t = 9 is x/sqrt(2.4e-5): float32 rounding grows by the same factor
    np.testing.assert_allclose(got_nc, want_nc, rtol=1e-5, atol=1e-5 / math.sqrt(ref_posterior(10, "squaredcos_cap_v2")[1][t]))


def test_step_at_t0_is_clipped_x0_exactly():
    s = ddpm.make_schedule(10)
    x, eps, z = _rand(1, (16, 8, 2), 2.0), _rand(2, (16, 8, 2)), _rand(3, (16, 8, 2)) * 100

    @jax.jit  # one program: x0 coefficient 1.0 and x_t coefficient 0.0 exactly, no noise
    def both(x, eps, z):
        return ddpm.step(s, eps, 0, x, z), ddpm.predict_x0(s, eps, 0, x, clip_sample=True)

    out, x0 = both(x, eps, z)
    assert float(s.posterior_x0_coef[0]) == 1.0 and float(s.posterior_xt_coef[0]) == 0.0
    np.testing.assert_array_equal(out, x0)
    assert float(jnp.abs(out).max()) <= 1.0


def test_step_traced_and_vector_timesteps():
    s = ddpm.make_schedule(10)
    x, eps, z = _rand(4, (3, 8, 2)), _rand(5, (3, 8, 2)), _rand(6, (3, 8, 2))
    t = jnp.array([0, 4, 9], jnp.int32)
    vec = ddpm.step(s, eps, t, x, z)
    for i in range(3):
        one = jax.jit(lambda tt, i=i: ddpm.step(s, eps[i], tt, x[i], z[i]))(t[i])
        np.testing.assert_allclose(vec[i], one, atol=1e-7)


def test_step_shape_errors():
    s = ddpm.make_schedule(10)
    x = jnp.zeros((2, 8, 2))
    with pytest.raises(ValueError, match="one shape"):
        ddpm.step(s, jnp.zeros((2, 8)), 3, x, x)
    with pytest.raises(ValueError, match="integer"):
        ddpm.step(s, x, 3.0, x, x)
    with pytest.raises(ValueError, match=r"in \[0, 9\]"):
        ddpm.step(s, x, 10, x, x)


# ---------------------------------------------------------------- whole chains
def _eps_fn(x, t):
    # a small deterministic "network" that depends on x and t
    return jnp.tanh(0.7 * x + 0.1 * t.astype(x.dtype)) - 0.2 * jnp.roll(x, 1, axis=-1)


def test_sample_jit_equals_python_loop_of_step():
    s = ddpm.make_schedule(10)
    key = jax.random.PRNGKey(0)
    x_T = jax.random.normal(key, (32, 8, 2))
    noises = ddpm.draw_chain_noise(jax.random.PRNGKey(1), 10, x_T.shape)
    assert noises.shape == (10, 32, 8, 2)
    got = jax.jit(lambda x, n: ddpm.sample(s, _eps_fn, x, noises=n))(x_T, noises)
    x = x_T
    for i, t in enumerate(range(9, -1, -1)):
        x = ddpm.step(s, _eps_fn(x, jnp.int32(t)), t, x, noises[i])
    np.testing.assert_allclose(got, x, atol=1e-6)
    # with a key: same as drawing the noises from that key
    k = jax.random.PRNGKey(7)
    np.testing.assert_allclose(
        ddpm.sample(s, _eps_fn, x_T, key=k),
        ddpm.sample(s, _eps_fn, x_T, noises=ddpm.draw_chain_noise(k, 10, x_T.shape)), atol=1e-7)


def test_sample_argument_errors():
    s = ddpm.make_schedule(10)
    x = jnp.zeros((4, 8, 2))
    with pytest.raises(ValueError, match="exactly one"):
        ddpm.sample(s, _eps_fn, x)
    with pytest.raises(ValueError, match="noises must have shape"):
        ddpm.sample(s, _eps_fn, x, noises=jnp.zeros((9, 4, 8, 2)))


def test_sample_vmaps_over_candidates():
    s = ddpm.make_schedule(10)
    x_T = jax.random.normal(jax.random.PRNGKey(2), (4, 8, 2))
    noises = ddpm.draw_chain_noise(jax.random.PRNGKey(3), 10, (4, 8, 2))
    batched = ddpm.sample(s, _eps_fn, x_T, noises=noises)
    per = jax.vmap(lambda x, n: ddpm.sample(s, _eps_fn, x, noises=n), in_axes=(0, 1))(x_T, noises)
    np.testing.assert_allclose(batched, per, atol=1e-6)


def test_ddim_timesteps():
    np.testing.assert_array_equal(ddpm.ddim_timesteps(1000, 5), [999, 799, 599, 399, 199])
    np.testing.assert_array_equal(ddpm.ddim_timesteps(1000, 5, "leading"), [800, 600, 400, 200, 0])
    np.testing.assert_array_equal(ddpm.ddim_timesteps(10, 10), np.arange(9, -1, -1))
    np.testing.assert_array_equal(ddpm.ddim_timesteps(10, 10, "leading"), np.arange(9, -1, -1))
    with pytest.raises(ValueError, match="num_steps"):
        ddpm.ddim_timesteps(10, 11)
    with pytest.raises(ValueError, match="spacing"):
        ddpm.ddim_timesteps(10, 5, "linspace")


@pytest.mark.parametrize("T,kind,n", [(10, "squaredcos_cap_v2", 10), (100, "linear", 100), (100, "linear", 3)])
def test_ddim_with_oracle_recovers_x0(T, kind, n):
    s = ddpm.make_schedule(T, kind)
    x0 = jnp.asarray(_rand(8, (6, 8, 2), 0.5))
    x_T = ddpm.add_noise(s, x0, jnp.asarray(_rand(9, (6, 8, 2))), T - 1)

    def oracle(x, t):  # the exact epsilon of x given the true x0
        return (x - s.sqrt_alphas_cumprod[t] * x0) / s.sqrt_one_minus_alphas_cumprod[t]

    out = jax.jit(lambda x: ddpm.ddim_sample(s, oracle, x, n))(x_T)
    np.testing.assert_allclose(out, x0, atol=1e-4)


def test_ddim_matches_numpy_loop():
    T, n = 100, 4
    s = ddpm.make_schedule(T, "linear")
    _, ab, *_ = ref_posterior(T, "linear")
    x_T = _rand(11, (3, 8, 2))
    eps = lambda x, t: np.sin(x) * 0.5 + 0.01 * t  # noqa: E731
    ts = ddpm.ddim_timesteps(T, n)
    x = x_T.astype(np.float64)
    for i, t in enumerate(ts):
        e = eps(x, t)
        x0 = (x - np.sqrt(1 - ab[t]) * e) / np.sqrt(ab[t])
        a_prev = ab[ts[i + 1]] if i + 1 < n else 1.0
        x = np.sqrt(a_prev) * x0 + np.sqrt(1 - a_prev) * e
    got = ddpm.ddim_sample(s, lambda x, t: jnp.sin(x) * 0.5 + 0.01 * t, jnp.asarray(x_T), n)
    np.testing.assert_allclose(got, x, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- diffusers (only if present)
def test_matches_diffusers_step_for_step():
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    sched = diffusers.DDPMScheduler(num_train_timesteps=10, beta_schedule="squaredcos_cap_v2",
                                    clip_sample=True, prediction_type="epsilon")
    sched.set_timesteps(10)
    s = ddpm.make_schedule(10)
    np.testing.assert_allclose(s.alphas_cumprod, sched.alphas_cumprod.numpy(), rtol=1e-6)
    x = _rand(40, (8, 8, 2))
    xt = torch.from_numpy(x.copy())
    for i, t in enumerate(sched.timesteps.tolist()):
        eps = _rand(50 + i, (8, 8, 2))
        # diffusers draws the variance noise from its generator: replay the same draw for ours
        z = torch.randn(xt.shape, generator=torch.Generator().manual_seed(i)).numpy()
        xt = sched.step(torch.from_numpy(eps), t, xt, generator=torch.Generator().manual_seed(i)).prev_sample
        x = np.asarray(ddpm.step(s, jnp.asarray(eps), t, jnp.asarray(x), jnp.asarray(z)))
        np.testing.assert_allclose(x, xt.numpy(), atol=2e-6, rtol=2e-6)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_ddim_oracle_recovers_x0_for_each_prediction_type(prediction_type):
    T, n = 1000, 3
    s = ddpm.make_schedule(T, "linear")
    x0 = jnp.asarray(_rand(8, (6, 8, 2), 0.5))
    x_T = jnp.asarray(_rand(9, (6, 8, 2)))  # pure noise: the oracle must still land on x0

    out = ddpm.ddim_sample(s, lambda x, t: _traced_oracle(s, x0, x, t, prediction_type),
                           x_T, n, prediction_type=prediction_type)
    np.testing.assert_allclose(out, x0, atol=2e-3 if prediction_type == "epsilon" else 1e-4)
    # the training target is the oracle's output at a noised x0
    t = jnp.asarray([999, 500, 3])
    noise = jnp.asarray(_rand(10, (3, 8, 2)))
    xt = ddpm.add_noise(s, x0[:3], noise, t)
    target = ddpm.training_target(s, x0[:3], noise, t, prediction_type)
    back_x0, back_eps = ddpm.x0_and_eps(s, target, t, xt, prediction_type)
    np.testing.assert_allclose(back_eps, noise, atol=2e-3)
    np.testing.assert_allclose(back_x0, x0[:3], atol=2e-2)


def _traced_oracle(s, x0, x, t, prediction_type):
    ab = s.alphas_cumprod[t]
    eps = (x - jnp.sqrt(ab) * x0) / jnp.sqrt(1 - ab)
    return {"epsilon": eps, "sample": x0,
            "v_prediction": jnp.sqrt(ab) * eps - jnp.sqrt(1 - ab) * x0}[prediction_type]


def test_velocity_matches_numpy():
    s = ddpm.make_schedule(1000, "linear")
    x0, noise = _rand(1, (4, 3)), _rand(2, (4, 3))
    t = np.array([0, 10, 500, 999])
    ab = np.asarray(s.alphas_cumprod, np.float64)[t][:, None]
    want = np.sqrt(ab) * noise - np.sqrt(1 - ab) * x0  # diffusers' get_velocity
    got = ddpm.training_target(s, jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(t), "v_prediction")
    np.testing.assert_allclose(got, want, atol=1e-5)
    with pytest.raises(ValueError, match="prediction_type"):
        ddpm.training_target(s, jnp.asarray(x0), jnp.asarray(noise), jnp.asarray(t), "x0")
