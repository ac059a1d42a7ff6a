"""Assemble `GuidanceParams` for a preset: shipped weights, or random ones for tests/benchmarks.

Shipped files live in `vanderer_jax/weights/` (see its manifest): `vae`, `policy` (base, plus
per-town fine-tunes `policy_<town>`), `nomad` (`nomad_<town>`), `world_model`. DP-RND's
target and initial predictor are random by design and drawn from a fixed key.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax import policy, strategies, world_model
from vanderer_jax.config import Preset
from vanderer_jax.guidance import GuidanceParams
from vanderer_jax.nets import rnd as rnd_net
from vanderer_jax.nets import vae as vae_net


def _needs(strategy: str | None) -> tuple[str, ...]:
    if strategy is None:
        return strategies.NETS + ("rnd",)
    spec = strategies.REGISTRY[strategy]
    return spec.nets + spec.random_nets


def _init_params(cfg: Preset, key, need: tuple[str, ...]) -> GuidanceParams:
    k = jax.random.split(key, 6)
    latent_shape = cfg.vae.latent_shape
    target = predictor = None
    if "rnd" in need:
        target, predictor = rnd_net.init_rnd(k[4], latent_shape)
    return GuidanceParams(
        vae=vae_net.init_vae(k[0], cfg.vae),
        policy=policy.init_policy(k[1], cfg.policy, latent_shape) if "policy" in need else None,
        world_model=(world_model.init_world_model(k[2], cfg.world_model, latent_shape)
                     if "world_model" in need else None),
        nomad=policy.init_nomad(k[3], cfg.nomad) if "nomad" in need else None,
        rnd_target=target,
        rnd_predictor_init=predictor,
    )


def random_params(cfg: Preset, key, strategy: str | None = None) -> GuidanceParams:
    """Randomly initialised nets of the preset's sizes (tests, benchmarks: NOT a trained agent).

    With `strategy`, only the nets that strategy needs are built (the others are None). Slow
    (flax inits op by op: ~30 s for the cpu preset on a 2-core CPU; jitting it compiled for longer
    still): to load weights, `param_templates` gives the structure without computing anything.
    The init runs on the host CPU and the nets are then put on the default device: on a GPU each
    of flax's small init ops is its own kernel (the paper preset's init took ~1 min on an H100).
    """
    cpu = _host_cpu()
    if cpu is None:
        return _init_params(cfg, key, _needs(strategy))
    with jax.default_device(cpu):
        params = _init_params(cfg, jax.device_put(key, cpu), _needs(strategy))
    return _to_default_device(params)


def _host_cpu():
    """The host CPU device when the default backend is an accelerator; None on the CPU itself, or
    where JAX_PLATFORMS leaves no cpu platform."""
    if jax.default_backend() == "cpu":
        return None
    try:
        return jax.devices("cpu")[0]
    except RuntimeError:
        return None


def _to_default_device(tree):
    """Arrays -> uncommitted arrays on the default device, as jnp.asarray makes them. A committed
    `jax.device_put(x, device)` would not do: jit specialises on committedness, so a guided step
    fed committed nets and uncommitted memory compiles again on its second call."""
    return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), tree)


def param_templates(cfg: Preset, strategy: str | None = None) -> GuidanceParams:
    """The nets' structure, shapes and dtypes (`jax.ShapeDtypeStruct` leaves), computing nothing:
    all that loading weights into them needs (~1 s, against ~30 s for `random_params`)."""
    return jax.eval_shape(functools.partial(_init_params, cfg, need=_needs(strategy)), jax.random.key(0))


def _vae_scale(manifest: dict, path) -> float:
    """The trained VAE's latent scale from its manifest: a number > 0 (a missing or zero one
    would silently scale the latents by 1.0 instead of the trained value)."""
    from vanderer_jax.train.checkpoint import manifest_path

    top = manifest.get("scale_factor")
    inner = (manifest.get("config") or {}).get("scale_factor") if isinstance(manifest.get("config"), dict) else None
    if top is not None and inner is not None and top != inner:
        raise ValueError(f"the manifest {manifest_path(path)} of the VAE weights records two scale_factors: "
                         f"{top!r} and config.scale_factor {inner!r}")
    scale = top if top is not None else inner
    ok = isinstance(scale, (int, float)) and not isinstance(scale, bool) and np.isfinite(scale) and scale > 0
    if not ok:
        raise ValueError(f"the manifest {manifest_path(path)} of the VAE weights records no usable scale_factor "
                         f"(got {scale!r}); it must be a number > 0 (the trained VAE's latent scale)")
    return float(scale)


def load_params(cfg: Preset, strategy: str, town: str | None = None,
                weights_dir: str | None = None, require_hash: bool = True) -> tuple[GuidanceParams, Preset, dict]:
    """Shipped (or `weights_dir`) weights for `strategy` in `town`.

    Returns (params, cfg with the VAE scale factor of the trained VAE, manifests). Raises
    FileNotFoundError naming the file when one is missing, ValueError for an unknown town or a
    file that does not fit (`weights.load_weights`), and for a VAE whose manifest has no
    scale_factor > 0; the VAE's config is compared with the manifest's like the other nets'.
    """
    from vanderer_jax import weights as W

    if strategy not in strategies.REGISTRY:
        raise ValueError(f"unknown strategy {strategy!r}; choose one of {sorted(strategies.NAMES)}")
    W.check_town(town)
    templates = param_templates(cfg, strategy)
    if "rnd" in strategies.REGISTRY[strategy].random_nets:  # random by design: real values
        target, predictor = rnd_net.init_rnd(jax.random.split(jax.random.key(0), 6)[4], cfg.vae.latent_shape)
        templates = templates._replace(rnd_target=target, rnd_predictor_init=predictor)
    manifests = {}

    def get(name, template, expected, per_town):
        params, manifest = W.load_weights(name, template, town=town if per_town else None,
                                          expected_config=expected, weights_dir=weights_dir,
                                          require_hash=require_hash)
        manifests[name] = manifest
        return params

    # the VAE's scale comes from its manifest; the rest of its config must match the preset's
    vae_path = W.weights_path("vae", None, weights_dir)
    scale = _vae_scale(W.read_manifest(vae_path, require_hash), vae_path)
    cfg = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, scale_factor=scale))
    vae = get("vae", templates.vae, cfg.vae, False)
    need = strategies.REGISTRY[strategy].nets
    out = templates._replace(vae=vae)
    if "policy" in need:
        out = out._replace(policy=get("policy", templates.policy, cfg.policy, True))
    if "world_model" in need:
        out = out._replace(world_model=get("world_model", templates.world_model, cfg.world_model, False))
    if "nomad" in need:
        out = out._replace(nomad=get("nomad", templates.nomad, cfg.nomad, True))
    return out, cfg, manifests
