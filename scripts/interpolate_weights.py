"""Weight-space interpolation between a base model and its fine-tune (WiSE-FT, Wortsman et al. 2022).

    python scripts/interpolate_weights.py --name policy --town town03 --base-dir vanderer_jax/weights \
        --finetune-dir build/w_ft6 --alpha 0.5 --out-dir build/w_wise

writes `<out-dir>/<name>_<town>.msgpack` (+ manifest) = (1 - alpha) * base + alpha * fine-tune,
every float leaf, stored as float16 like the shipped weights. alpha = 0 is the base, 1 the
fine-tune. Both files must hold the same tree (same config); the manifest records both sha256s
and alpha. With --base-is-finetune the base is the town's fine-tune in --base-dir, so two
fine-tunes of one base net blend. A fine-tune that fixes one failure but adds another can keep
part of both models' behaviour this way, at no training cost.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def interpolate(base, finetune, alpha: float):
    """(1 - alpha) * base + alpha * finetune over two pytrees of the same structure (float leaves in
    float32; other leaves must be equal and are taken from base). ValueError on a mismatch."""
    import jax

    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha!r}")
    sb, sf = jax.tree_util.tree_structure(base), jax.tree_util.tree_structure(finetune)
    if sb != sf:
        raise ValueError("base and fine-tune hold different trees (not the same net / config)")

    def mix(a, b):
        a, b = np.asarray(a), np.asarray(b)
        if a.shape != b.shape:
            raise ValueError(f"leaf shapes differ: {a.shape} vs {b.shape}")
        if not np.issubdtype(a.dtype, np.floating):
            if not np.array_equal(a, b):
                raise ValueError("a non-float leaf differs between base and fine-tune")
            return a
        return ((1.0 - alpha) * a.astype(np.float32) + alpha * b.astype(np.float32)).astype(np.float32)

    return jax.tree_util.tree_map(mix, base, finetune)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", default="policy", choices=("policy", "nomad"))
    p.add_argument("--town", required=True, help="the fine-tune's town (<name>_<town>.msgpack)")
    p.add_argument("--base-dir", default="vanderer_jax/weights", help="holds <name>.msgpack, the base")
    p.add_argument("--base-is-finetune", action="store_true",
                   help="the base is <base-dir>/<name>_<town>.msgpack, another fine-tune of the same town "
                        "(a blend of two fine-tunes that share their base net)")
    p.add_argument("--finetune-dir", required=True, help="holds <name>_<town>.msgpack, the fine-tune")
    p.add_argument("--alpha", type=float, required=True, help="0 = base, 1 = fine-tune")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out-dir", required=True)
    args = p.parse_args(argv)
    if not 0.0 <= args.alpha <= 1.0:
        p.error("--alpha must be in [0, 1]")

    from vanderer_jax import pretrained
    from vanderer_jax import weights as W
    from vanderer_jax.config import get_preset
    from vanderer_jax.train import checkpoint as ckpt
    from vanderer_jax.train import trainers as tr

    preset = get_preset(args.preset)
    kind_cfg = {"policy": preset.policy, "nomad": preset.nomad}[args.name]
    tmpl = getattr(pretrained.param_templates(preset, "random"), args.name)
    base_ft_path = os.path.join(args.base_dir, f"{args.name}_{args.town}.msgpack")
    if args.base_is_finetune and not os.path.exists(base_ft_path):
        p.error(f"--base-is-finetune: no fine-tune {base_ft_path}")  # else the base net would load
    base, bm = W.load_weights(args.name, tmpl, town=args.town if args.base_is_finetune else None,
                              expected_config=kind_cfg, weights_dir=args.base_dir)
    ft_path = os.path.join(args.finetune_dir, f"{args.name}_{args.town}.msgpack")
    if not os.path.exists(ft_path):
        p.error(f"no fine-tune {ft_path}")
    ft, fm = W.load_weights(args.name, tmpl, town=args.town, expected_config=kind_cfg,
                            weights_dir=args.finetune_dir)
    mixed = interpolate(base, ft, args.alpha)
    # the fine-tune's manifest (config, town, data) without what describes its file or its losses,
    # which the mixture does not have
    drop = ("file", "sha256", "num_bytes", "param_count", "tree", "final_loss", "val_loss", "val_loss_stored",
            "val_loss_base", "selection")
    meta = {k: v for k, v in fm.items() if k not in drop}
    meta["interpolation"] = {"alpha": args.alpha, "base_sha256": bm.get("sha256"),
                             "finetune_sha256": fm.get("sha256"),
                             "rule": "(1 - alpha) * base + alpha * fine-tune, every float leaf (WiSE-FT)"}
    os.makedirs(args.out_dir, exist_ok=True)
    out = ckpt.save_params(os.path.join(args.out_dir, f"{args.name}_{args.town}.msgpack"),
                           tr.params_as_stored(mixed, "float16"), meta)
    print(f"wrote {out} (alpha {args.alpha:g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
