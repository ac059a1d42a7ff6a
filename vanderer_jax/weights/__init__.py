"""Shipped trained weights: `<name>.msgpack` (flax msgpack) + `<name>.json` (manifest) in this folder.

Per-town fine-tunes are `<name>_<town>.msgpack`; `load_weights(name, template, town=...)` uses the
per-town file when it exists and falls back to the base `<name>.msgpack` otherwise. Errors name
the files looked for and the expected config (see `vanderer_jax.train.checkpoint`). Never pickle.
"""

from __future__ import annotations

from pathlib import Path

from vanderer_jax.train.checkpoint import load_params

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


def load_weights(name: str, template, town: str | None = None, expected_config=None, weights_dir=None):
    """Load weights `name` (per-town when available) into `template`'s structure -> (params, manifest).

    Raises FileNotFoundError (no file; names the files tried and the expected config) or ValueError
    (tree/shape/config mismatch or corrupted file; names the file and the expected config).
    """
    try:
        path = weights_path(name, town, weights_dir)
    except FileNotFoundError as e:
        from vanderer_jax.train.checkpoint import _describe

        raise FileNotFoundError(f"{e}; expected config: {_describe(expected_config)}") from None
    return load_params(path, template, expected_config=expected_config)


__all__ = ["WEIGHTS_DIR", "available", "candidates", "load_weights", "weights_path"]
