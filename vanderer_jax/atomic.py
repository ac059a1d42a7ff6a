"""Atomic file writes (temp file in the same folder, fsync, os.replace): an interrupted run never
leaves a half-written shard, checkpoint, manifest or result behind.

The temp file is `.<name>.<8 random chars>.atomic.tmp` beside the target. A process killed with
SIGKILL mid-write cannot remove it; `clean_stale_temps(folder, older_than)` removes such leftovers
(the sweep does, in its runs folder, for temp files older than its start).
"""

from __future__ import annotations

import json
import os
import re
import tempfile
import time
from typing import Any, Callable

TMP_SUFFIX = ".atomic.tmp"
# this module's temp names (and the `.<name>.<8 chars>.tmp` ones it made before TMP_SUFFIX)
_TMP_RE = re.compile(r"^\..+\.[A-Za-z0-9_]{8}(\.atomic)?\.tmp$")

# read once (os.umask can only be read by setting it, which is not thread-safe)
_UMASK = os.umask(0o022)
os.umask(_UMASK)


def atomic_write(path, write_fn: Callable) -> None:
    """Call `write_fn(binary_file)` on a temp file beside `path`, then move it into place."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=TMP_SUFFIX, dir=d)
    try:
        # mkstemp creates 0600; give the file the mode a plain open() would (0666 & ~umask)
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_bytes(path, data: bytes) -> None:
    atomic_write(path, lambda f: f.write(data))


def atomic_write_json(path, obj: Any, indent: int = 1, sort_keys: bool = True) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=indent, sort_keys=sort_keys) + "\n").encode())


def is_temp_name(name: str) -> bool:
    """Whether a file name is one of `atomic_write`'s temp files."""
    return bool(_TMP_RE.match(name))


def clean_stale_temps(folder, older_than: float | None = None, grace_s: float = 5.0) -> list[str]:
    """Remove `atomic_write` temp files in `folder` (not recursive) last modified before
    `older_than - grace_s` (a time.time(); None = now): leftovers of writers killed mid-write. A
    write in flight keeps its temp file fresh, and the grace spares one that has just begun.
    Returns the paths removed; a folder that does not exist holds none."""
    folder = os.fspath(folder)
    cutoff = (time.time() if older_than is None else older_than) - grace_s
    removed = []
    try:
        names = os.listdir(folder)
    except FileNotFoundError:
        return removed
    for name in names:
        if not is_temp_name(name):
            continue
        p = os.path.join(folder, name)
        try:
            if os.path.isfile(p) and os.stat(p).st_mtime < cutoff:
                os.remove(p)
                removed.append(p)
        except FileNotFoundError:  # another cleaner or its writer got there first
            continue
    return removed
