"""Parameter checkpoints: flax msgpack + a JSON manifest beside it. Never pickle.

`save_params("x.msgpack", params, {"config": cfg, ...})` writes `x.msgpack` (flax.serialization
msgpack of the parameter pytree) and `x.json` (the manifest: your entries, the config as a dict,
the sha256 of the msgpack bytes, the parameter tree's shapes, the parameter count, the format),
each atomically (temporary file in the same folder + os.replace).

`load_params(path, template, expected_config=None) -> (params, manifest)` restores into the
structure of `template` (arrays or ShapeDtypeStructs, e.g. from `jax.eval_shape`) and raises
  FileNotFoundError  when the file is missing,
  ValueError         when the tree or a shape differs from the template, the bytes do not match
                     the manifest's hash, or the stored config differs from `expected_config`;
each message names the file and the expected config.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization, traverse_util

from vanderer_jax.atomic import atomic_write_bytes

FORMAT = "flax-msgpack/1"


def manifest_path(path) -> Path:
    """`x.msgpack` -> `x.json` (any other name: name + '.json')."""
    p = Path(path)
    return p.with_suffix(".json") if p.suffix == ".msgpack" else p.with_name(p.name + ".json")


def _jsonable(obj):
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        return obj.item()
    if isinstance(obj, (np.ndarray, jax.Array)):
        return np.asarray(obj).tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj


def config_dict(cfg) -> dict | None:
    """A config (dataclass or dict) as a JSON-compatible dict (tuples become lists)."""
    if cfg is None:
        return None
    return json.loads(json.dumps(_jsonable(cfg)))


def _shape(x) -> tuple[int, ...]:
    return tuple(x.shape) if hasattr(x, "shape") else tuple(np.shape(x))


def _flat_state(tree) -> dict[str, Any]:
    state = serialization.to_state_dict(tree)
    if not isinstance(state, dict):
        return {"": state}
    return {"/".join(str(k) for k in key): v for key, v in traverse_util.flatten_dict(state).items()}


def save_params(path, params, manifest: dict | None = None) -> Path:
    """Write `params` to `path` (msgpack) and the manifest to `manifest_path(path)`. Returns path."""
    path = Path(path)
    params = jax.device_get(params)
    data = serialization.to_bytes(params)
    flat = _flat_state(params)
    man = dict(config_dict(manifest or {}))
    man.update(
        format=FORMAT,
        file=path.name,
        sha256=hashlib.sha256(data).hexdigest(),
        num_bytes=len(data),
        param_count=int(sum(math.prod(_shape(v)) for v in flat.values())),
        tree={k: [list(_shape(v)), str(np.asarray(v).dtype)] for k, v in flat.items()},
    )
    atomic_write_bytes(path, data)
    atomic_write_bytes(manifest_path(path), (json.dumps(man, indent=1, sort_keys=True) + "\n").encode())
    return path


def _describe(expected_config) -> str:
    if expected_config is None:
        return "(no config given)"
    name = type(expected_config).__name__ if dataclasses.is_dataclass(expected_config) else "config"
    return f"{name} {json.dumps(config_dict(expected_config), sort_keys=True)}"


def read_manifest(path) -> dict | None:
    mp = manifest_path(path)
    if not mp.exists():
        return None
    with open(mp) as f:
        return json.load(f)


def _config_diffs(stored: dict, expected_config) -> list[str]:
    want = config_dict(expected_config)
    defaults = {}
    if dataclasses.is_dataclass(expected_config):
        for f in dataclasses.fields(expected_config):
            if f.default is not dataclasses.MISSING:
                defaults[f.name] = config_dict({"v": f.default})["v"]
            elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
                defaults[f.name] = config_dict({"v": f.default_factory()})["v"]  # type: ignore[misc]
    diffs = []
    # settings that only change how trained weights are used (e.g. the number of sampling steps)
    free = set(getattr(expected_config, "INFERENCE_ONLY", ()))
    for k, v in want.items():
        if k in free:
            continue
        if k in stored:
            if stored[k] != v:
                diffs.append(f"{k}: file has {stored[k]!r}, expected {v!r}")
        elif k not in defaults or defaults[k] != v:
            # a field added after the file was written is fine if it has its default value
            diffs.append(f"{k}: not in the file's config, expected {v!r}")
    for k in stored:
        if k not in want:
            diffs.append(f"{k}: in the file's config ({stored[k]!r}) but not in the expected config")
    return diffs


def load_params(path, template, expected_config=None):
    """Restore the parameters at `path` into the structure of `template` -> (params, manifest).

    `manifest` is the JSON manifest ({} when the file has none; a manifest is required when
    `expected_config` is given).
    """
    path = Path(path)
    what = f"expected config: {_describe(expected_config)}"
    if not path.exists():
        raise FileNotFoundError(f"weights file {path} not found; {what}")
    data = path.read_bytes()
    manifest = read_manifest(path)
    if manifest is not None and manifest.get("sha256") not in (None, hashlib.sha256(data).hexdigest()):
        raise ValueError(f"weights file {path} does not match the sha256 in its manifest "
                         f"{manifest_path(path)} (corrupted or replaced); {what}")
    if expected_config is not None:
        if manifest is None:
            raise ValueError(f"weights file {path} has no manifest {manifest_path(path)}, so its config "
                             f"cannot be checked; {what}")
        stored = manifest.get("config")
        if not isinstance(stored, dict):
            raise ValueError(f"the manifest of weights file {path} records no config; {what}")
        diffs = _config_diffs(stored, expected_config)
        if diffs:
            raise ValueError(f"weights file {path} was trained with a different config: "
                             + "; ".join(diffs) + f". {what}")
    try:
        state = serialization.msgpack_restore(data)
    except Exception as e:  # noqa: BLE001 - any decode failure is a bad file
        raise ValueError(f"weights file {path} is not a flax msgpack file ({e}); {what}") from e

    want = _flat_state(template)
    have = {"/".join(str(k) for k in key): v
            for key, v in traverse_util.flatten_dict(state).items()} if isinstance(state, dict) else {"": state}
    problems = []
    for k in sorted(set(want) - set(have)):
        problems.append(f"missing {k or '<root>'} {_shape(want[k])}")
    for k in sorted(set(have) - set(want)):
        problems.append(f"unexpected {k or '<root>'} {_shape(have[k])}")
    for k in sorted(set(want) & set(have)):
        if _shape(want[k]) != _shape(have[k]):
            problems.append(f"{k}: file has shape {_shape(have[k])}, expected {_shape(want[k])}")
    if problems:
        shown = "; ".join(problems[:8]) + (f"; ... ({len(problems)} differences)" if len(problems) > 8 else "")
        raise ValueError(f"weights file {path} does not fit the expected parameter tree: {shown}. {what}")

    # cast to the template's dtypes, then rebuild the template's structure (NamedTuples included)
    def cast(t, v):
        dt = getattr(t, "dtype", None)
        return np.asarray(v, dtype=dt) if dt is not None else np.asarray(v)

    tstate = serialization.to_state_dict(template)
    if not isinstance(tstate, dict):
        params = cast(template, state)
    else:
        flat_t = traverse_util.flatten_dict(tstate, keep_empty_nodes=True)
        flat_s = traverse_util.flatten_dict(state)
        casted = traverse_util.unflatten_dict(
            {k: (t if t is traverse_util.empty_node else cast(t, flat_s[k])) for k, t in flat_t.items()})
        params = serialization.from_state_dict(template, casted)
    params = jax.tree_util.tree_map(lambda x: jax.numpy.asarray(x), params)
    return params, (manifest or {})
