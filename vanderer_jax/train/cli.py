"""`vanderer train vae|policy|nomad|world_model`: train one net on a collected data set.

    vanderer train vae         --preset cpu --data data/ --out W --budget-s 600
    vanderer train policy      --preset cpu --data data/ --out W --steps 20000      (needs W/vae.msgpack)
    vanderer train policy      --preset cpu --data data/ --out W --steps 2000 --town town01 --init W/policy.msgpack
    vanderer train nomad       --preset cpu --data data/ --out W --steps 20000 [--town .. --init ..]
    vanderer train world_model --preset cpu --data data/ --out W --steps 20000      (needs W/vae.msgpack)

Writes `W/<name>.msgpack` + `W/<name>.json` (name = net, or net_<town> for a fine-tune; the
manifest holds the config, the data hash, the town hash, steps, losses, device, and for the VAE
the latent scale factor), a resumable train-state checkpoint `W/<name>.ckpt.msgpack` (a rerun
continues from it: same step count, same schedule; `--no-resume` starts over), the loss curve
as JSON lines in `W/train_log.jsonl` and `W/<name>_curve.png`. Latents of the data set are cached
in `W/latents_<vae>_<data>.npz`.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from vanderer_jax.atomic import atomic_write

NETS = ("vae", "policy", "nomad", "world_model")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("net", choices=NETS)
    p.add_argument("--preset", default="cpu", help="paper | cpu | cpu_fast | tiny")
    p.add_argument("--data", required=True, help="data directory written by `vanderer collect`")
    p.add_argument("--out", required=True, help="weights directory")
    p.add_argument("--steps", type=int, default=None, help="optimiser steps (total, resume included)")
    p.add_argument("--budget-s", type=float, default=None, help="or: train for this many seconds")
    p.add_argument("--town", default=None, help="fine-tune on this town only (policy / nomad)")
    p.add_argument("--init", default=None, help="start from these weights (the base model of a fine-tune)")
    p.add_argument("--vae", default=None, help="VAE weights for latents (default OUT/vae.msgpack)")
    p.add_argument("--batch-size", type=int, default=None)
    p.add_argument("--lr", type=float, default=None)
    p.add_argument("--val-fraction", type=float, default=0.1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-resume", action="store_true")
    p.add_argument("--wm-yaw", default="chord", choices=("chord", "pose"),
                   help="world-model dyaw: chord direction (as at planning time) or true relative yaw")
    p.add_argument("--quiet", action="store_true")


def _load_vae(path: str, preset):
    import jax

    from vanderer_jax.nets import vae as vae_net
    from vanderer_jax.train import checkpoint as ckpt

    tmpl = jax.eval_shape(lambda k: vae_net.init_vae(k, preset.vae), jax.random.PRNGKey(0))
    params, man = ckpt.load_params(path, tmpl)
    scale = man.get("scale_factor")
    if not scale:
        raise ValueError(f"{path}: the VAE manifest records no scale_factor (train it with `vanderer train vae`)")
    cfg_rec = man.get("config", {})
    for k in ("image_size", "latent_channels", "channels"):
        want = getattr(preset.vae, k)
        have = cfg_rec.get(k)
        if have is not None and (list(have) if isinstance(want, tuple) else have) != (list(want) if isinstance(want, tuple) else want):
            raise ValueError(f"{path}: VAE trained with {k}={have}, preset {preset.name} has {want}")
    return params, dataclasses.replace(preset.vae, scale_factor=float(scale)), man


def _latents(vae_params, vcfg, vae_sha: str, data, split: str, out: str, data_hash: str):
    from vanderer_jax.data import dataset as ds

    path = os.path.join(out, f"latents_{vae_sha[:12]}_{data_hash[:12]}_{split}.npz")
    if os.path.exists(path):
        with np.load(path, allow_pickle=False) as z:
            lat = z["latents"]
        if lat.shape[0] == len(data):
            return lat
    lat = ds.encode_latents(vae_params, vcfg, data.frames, chunk=256)
    atomic_write(path, lambda f: np.savez(f, latents=lat))
    return lat


def run(args) -> int:
    import jax

    from vanderer_jax.config import get_preset
    from vanderer_jax.data import dataset as ds
    from vanderer_jax.train import checkpoint as ckpt
    from vanderer_jax.train import trainers as tr

    preset = get_preset(args.preset)
    if args.steps is None and args.budget_s is None:
        raise ValueError("give --steps N or --budget-s SECONDS")
    if args.town and args.net not in ("policy", "nomad"):
        raise ValueError("--town (a per-town fine-tune) applies to policy and nomad only")
    if args.town and not args.init:
        raise ValueError("--town needs --init BASE.msgpack (the fine-tune starts from the base model)")
    dm = ds.read_manifest(args.data)
    if dm["image_size"] != preset.vae.image_size:
        raise ValueError(f"{args.data} holds {dm['image_size']}px frames; preset {preset.name} expects "
                         f"{preset.vae.image_size}px")
    if args.town and args.town not in dm.get("per_town", {}):
        raise ValueError(f"town {args.town!r} has no data in {args.data} (has {sorted(dm.get('per_town', {}))})")
    os.makedirs(args.out, exist_ok=True)
    towns = sorted(dm.get("per_town", {}))
    train = ds.load_expert_data(args.data, towns=towns, split="train", val_fraction=args.val_fraction)
    val = ds.load_expert_data(args.data, towns=towns, split="val", val_fraction=args.val_fraction)
    name = args.net if not args.town else f"{args.net}_{args.town}"
    log_path = os.path.join(args.out, "train_log.jsonl")
    ckpt_path = os.path.join(args.out, f"{name}.ckpt.msgpack")
    tc = tr.DEFAULTS[args.net]
    if args.init and args.net in ("policy", "nomad"):
        tc = dataclasses.replace(tc, lr=tc.lr * tr.FINETUNE_LR_FRAC, warmup_frac=0.0)
    if args.batch_size:
        tc = dataclasses.replace(tc, batch_size=args.batch_size)
    if args.lr:
        tc = dataclasses.replace(tc, lr=args.lr)
    tc = dataclasses.replace(tc, seed=args.seed)
    kw = dict(tc=tc, steps=args.steps, budget_s=args.budget_s, ckpt_path=ckpt_path, log_path=log_path,
              progress=not args.quiet, seed=args.seed, resume=not args.no_resume)
    print(f"train {name}: preset {preset.name}, {len(train)} train / {len(val)} val frames, "
          f"device {jax.devices()[0].device_kind}")
    t0 = time.time()
    extra = {}
    if args.net == "vae":
        res = tr.train_vae(train, val, preset.vae, **kw)
        extra["scale_factor"] = res.config.scale_factor
    else:
        if args.net in ("policy", "world_model"):
            vae_path = args.vae or os.path.join(args.out, "vae.msgpack")
            vae_params, vcfg, vman = _load_vae(vae_path, preset)
            lat_tr = _latents(vae_params, vcfg, vman["sha256"], train, "train", args.out, dm["content_hash"])
            lat_va = _latents(vae_params, vcfg, vman["sha256"], val, "val", args.out, dm["content_hash"])
            extra["vae"] = {"file": os.path.abspath(vae_path), "sha256": vman["sha256"],
                            "scale_factor": vcfg.scale_factor}
            latent_shape = vcfg.latent_shape
        init = None
        if args.init:
            from vanderer_jax import policy, world_model

            cfg = {"policy": preset.policy, "nomad": preset.nomad, "world_model": preset.world_model}[args.net]
            if args.net == "policy":
                tmpl = jax.eval_shape(lambda k: policy.init_policy(k, cfg, latent_shape), jax.random.PRNGKey(0))
            elif args.net == "nomad":
                tmpl = jax.eval_shape(lambda k: policy.init_nomad(k, cfg), jax.random.PRNGKey(0))
            else:
                tmpl = jax.eval_shape(lambda k: world_model.init_world_model(k, cfg, latent_shape),
                                      jax.random.PRNGKey(0))
            init, iman = ckpt.load_params(args.init, tmpl, expected_config=cfg)
            extra["init"] = {"file": os.path.abspath(args.init), "sha256": iman.get("sha256")}
        if args.net == "policy":
            res = tr.train_policy_net("policy", train, val, lat_tr, lat_va, preset.policy, latent_shape,
                                      init=init, town=args.town, **kw)
        elif args.net == "nomad":
            if preset.nomad.image_size != dm["image_size"]:
                raise ValueError(f"NoMaDConfig.image_size={preset.nomad.image_size} != data {dm['image_size']}px")
            res = tr.train_policy_net("nomad", train, val, train.frames, val.frames, preset.nomad,
                                      init=init, town=args.town, **kw)
        else:
            res = tr.train_world_model(train, val, lat_tr, lat_va, preset.world_model, latent_shape,
                                       yaw_mode=args.wm_yaw, init=init, **kw)
    manifest = {"net": args.net, "config": res.config, "preset": preset.name, "data_hash": dm["content_hash"],
                "town_hash": dm.get("town_hash"), "device": str(jax.devices()[0].device_kind),
                "town": args.town, **res.info, **extra}
    path = ckpt.save_params(os.path.join(args.out, f"{name}.msgpack"), res.params, manifest)
    tr.plot_curves(log_path, os.path.join(args.out, f"{name}_curve.png"))
    print(f"{name}: {res.info['steps']} steps in {time.time() - t0:.1f}s, final loss {res.info['final_loss']:.5f}, "
          f"val {res.info['val_loss']} -> {path}")
    return 0
