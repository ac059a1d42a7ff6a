"""Shipped trained weights: `<name>.msgpack` (flax msgpack) + `<name>.json` (manifest) in this folder.

Per-town fine-tunes are `<name>_<town>.msgpack`; `load_weights(name, template, town=...)` uses the
per-town file when it exists and falls back to the base `<name>.msgpack` otherwise (a town that is
not one of the towns is an error, not a fallback). Errors name the files looked for and the
expected config (see `vanderer_jax.train.checkpoint`). Every file needs a manifest that is JSON and
records the file's sha256 (`require_hash=False` opts out), and weights that are not finite are
refused. Never pickle.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vanderer_jax.train.checkpoint import load_params, manifest_path

WEIGHTS_DIR = Path(__file__).resolve().parent


def candidates(name: str, town: str | None = None, weights_dir=None) -> list[Path]:
    """The files `load_weights` tries, in order."""
    root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    out = []
    if town:
        out.append(root / f"{name}_{town}.msgpack")
    out.append(root / f"{name}.msgpack")
    return out


def weights_path(name: str, town: str | None = None, weights_dir=None) -> Path:
    """The file `load_weights` would read; FileNotFoundError naming every file tried if none exists."""
    tried = candidates(name, town, weights_dir)
    for p in tried:
        if p.exists():
            return p
    raise FileNotFoundError("no weights file for " + repr(name) + (f" (town {town!r})" if town else "")
                            + ": tried " + ", ".join(str(p) for p in tried))


def available(weights_dir=None) -> list[str]:
    """Names of the weight files present (without .msgpack)."""
    root = Path(weights_dir) if weights_dir is not None else WEIGHTS_DIR
    return sorted(p.stem for p in root.glob("*.msgpack"))


def check_town(town: str | None) -> None:
    """ValueError unless `town` is None or one of the towns (a typo would silently load the base
    weights instead of the town's fine-tune)."""
    if town is None:
        return
    from vanderer_jax.env.towns import TOWN_NAMES

    if town not in TOWN_NAMES:
        raise ValueError(f"unknown town {town!r}; valid towns: {', '.join(TOWN_NAMES)}")


def read_manifest(path, require_hash: bool = True) -> dict:
    """The manifest of weights file `path`, checked: it exists, is a JSON object and (unless
    `require_hash=False`) records a sha256. ValueError naming the file otherwise."""
    mp = manifest_path(path)
    if not mp.exists():
        if not require_hash:
            return {}
        raise ValueError(f"weights file {path} has no manifest {mp}, so its sha256 cannot be checked "
                         "(pass require_hash=False to load it unchecked)")
    try:
        with open(mp) as f:
            man = json.load(f)
    except (ValueError, UnicodeDecodeError) as e:  # JSONDecodeError is a ValueError
        raise ValueError(f"the manifest {mp} of weights file {path} is not valid JSON ({e})") from None
    if not isinstance(man, dict):
        raise ValueError(f"the manifest {mp} of weights file {path} must be a JSON object, got "
                         f"{type(man).__name__}")
    sha = man.get("sha256")
    if require_hash and not (isinstance(sha, str) and len(sha) == 64):
        raise ValueError(f"the manifest {mp} of weights file {path} records no sha256 (got {sha!r}): "
                         "the file cannot be checked (pass require_hash=False to load it unchecked)")
    return man


def check_finite(params, path) -> None:
    """ValueError naming the file and the first parameter that holds a NaN or an inf."""
    import jax

    leaves, _ = jax.tree_util.tree_flatten_with_path(params)
    for kp, x in leaves:
        a = np.asarray(x)
        if np.issubdtype(a.dtype, np.inexact) and not np.all(np.isfinite(a)):
            bad = int(a.size - np.count_nonzero(np.isfinite(a)))
            raise ValueError(f"weights file {path}: parameter {jax.tree_util.keystr(kp)} holds {bad} of "
                             f"{a.size} non-finite values (NaN/inf); refusing to load it")


def load_weights(name: str, template, town: str | None = None, expected_config=None, weights_dir=None,
                 require_hash: bool = True):
    """Load weights `name` (per-town when available) into `template`'s structure -> (params, manifest).

    Raises FileNotFoundError (no file; names the files tried and the expected config) or ValueError
    (unknown town; manifest missing, not JSON or without sha256 unless `require_hash=False`;
    tree/shape/config mismatch, corrupted file or non-finite values; names the file and the
    expected config).
    """
    check_town(town)
    try:
        path = weights_path(name, town, weights_dir)
    except FileNotFoundError as e:
        from vanderer_jax.train.checkpoint import _describe

        raise FileNotFoundError(f"{e}; expected config: {_describe(expected_config)}") from None
    read_manifest(path, require_hash)  # checked before the loader reads it
    params, manifest = load_params(path, template, expected_config=expected_config)
    check_finite(params, path)
    return params, manifest


__all__ = ["WEIGHTS_DIR", "available", "candidates", "check_finite", "check_town", "load_weights",
           "read_manifest", "weights_path"]
