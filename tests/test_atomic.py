"""Atomic writes: all-or-nothing, and files get the mode a plain open() gives them."""

import json
import os
import stat

import pytest

from vanderer_jax import atomic


def test_atomic_write_json_mode_and_content(tmp_path):
    p = tmp_path / "r.json"
    atomic.atomic_write_json(p, {"a": 1})
    assert json.loads(p.read_text()) == {"a": 1}
    assert stat.S_IMODE(os.stat(p).st_mode) == 0o666 & ~atomic._UMASK  # not mkstemp's 0600
    assert [f.name for f in tmp_path.iterdir()] == ["r.json"]  # no temp file left


def test_atomic_write_failure_keeps_old_file(tmp_path):
    p = tmp_path / "r.json"
    atomic.atomic_write_json(p, {"a": 1})

    def boom(f):
        f.write(b"half")
        raise RuntimeError("interrupted")

    with pytest.raises(RuntimeError):
        atomic.atomic_write(p, boom)
    assert json.loads(p.read_text()) == {"a": 1}
    assert [f.name for f in tmp_path.iterdir()] == ["r.json"]
