"""The `vanderer` command line: --version, list, --help defaults, argument checks before any
compute, Ctrl-C (a real SIGINT), metrics.json's types and config, show's pose warnings, and the
silenced warp notice. Runs use the tiny preset with random nets and 2-3 calls."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import cli, explore_cli, strategies
from vanderer_jax.config import PRESETS, STRATEGIES, get_preset

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WARP = "Failed to import warp"


def _env():
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    env.setdefault("JAX_PLATFORMS", "cpu")
    return env


def test_version_and_every_help_shows_defaults(capsys):
    assert cli.main(["--version"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("vanderer-jax ") and out.split()[1][0].isdigit()
    for name, want in (("explore", "(default: 300)"), ("show", "(default: 800)"), ("train", "(default: cpu)")):
        with pytest.raises(SystemExit) as e:
            cli.main([name, "--help"])
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert want in out, (name, out)
        assert "(default: None)" not in out and "(default: False)" not in out


def test_list_names_towns_methods_presets_and_which_ship_weights(capsys):
    assert cli.main(["list"]) == 0
    out = capsys.readouterr().out
    lines = {ln.split()[0]: ln for ln in out.splitlines() if ln.startswith("  ")}
    for town in ("town01", "town02", "town03", "town04", "town05"):
        assert "m square" in lines[town]
    for method in STRATEGIES:
        assert len(lines[method]) > len(method) + 20  # a description
    for alias, target in strategies.ALIASES.items():
        assert alias in lines[target]
    assert set(PRESETS) <= set(lines)
    assert "no weights ship" not in lines["cpu"] and "weights ship" in lines["cpu"]
    assert "the cpu preset's" in lines["cpu_fast"]
    assert "no weights ship" in lines["paper"] and "device_train.sh --preset paper" in lines["paper"]
    assert "no weights ship" in lines["tiny"]
    assert explore_cli.shipped_presets() == {"cpu": "cpu", "cpu_fast": "cpu"}


def test_bad_explore_input_is_one_line_error_before_jax_loads(tmp_path):
    """Each bad input: exit code 2, one line on stderr, nothing written, JAX never imported."""
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    used = tmp_path / "used"
    used.mkdir()
    (used / "metrics.json").write_text("{}")
    fresh = str(tmp_path / "fresh")
    ok = ["--preset", "tiny", "--random-init", "--calls", "2"]
    cases = [
        (["--out", str(a_file), *ok], "is a file"),
        (["--out", "/proc/vanderer_x", *ok], "cannot be written"),
        (["--out", str(a_file / "sub"), *ok], "cannot be written"),
        (["--out", str(used), *ok], "already holds a run"),
        (["--out", fresh, "--preset", "paper"], "no weights ship for preset 'paper'"),
        (["--out", fresh, "--preset", "tiny", "--calls", "2"], "no weights ship for preset 'tiny'"),
        (["--out", fresh, *ok, "--town", "town9"], "unknown town"),
        (["--out", fresh, *ok, "--method", "magic"], "unknown method"),
        (["--out", fresh, *ok, "--preset", "huge"], "unknown preset"),
        (["--out", fresh, *ok, "--cost", "cheap"], "cost spec"),
        (["--out", fresh, *ok, "--calls", "0"], "--calls"),
        (["--out", fresh, "--preset", "tiny", "--weights", str(tmp_path / "none")], "vae.msgpack"),
    ]
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o555)
        cases.append((["--out", str(ro / "run"), *ok], "cannot be written"))
    script = textwrap.dedent("""
        import contextlib, io, json, sys, time
        from vanderer_jax import cli
        out = []
        for argv in json.loads(sys.argv[1]):
            err, t0 = io.StringIO(), time.perf_counter()
            with contextlib.redirect_stderr(err):
                rc = cli.main(["explore", *argv])
            out.append([rc, err.getvalue(), time.perf_counter() - t0])
        print(json.dumps({"results": out, "jax": "jax" in sys.modules}))
    """)
    res = subprocess.run([sys.executable, "-c", script, json.dumps([c for c, _ in cases])], capture_output=True,
                         text=True, env=_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    got = json.loads(res.stdout.strip().splitlines()[-1])
    for (argv, msg), (rc, err, seconds) in zip(cases, got["results"]):
        assert rc == 2, (argv, err)
        assert err.count("\n") == 1 and err.startswith("vanderer explore: error: ") and msg in err, (argv, err)
        assert seconds < 5, (argv, seconds)
    assert not got["jax"]  # refused before JAX (or any net) loaded
    assert not os.path.exists(fresh) and not os.path.exists("/proc/vanderer_x")
    assert sorted(os.listdir(tmp_path)) == sorted(["a_file", "used"] + (["ro"] if os.geteuid() != 0 else []))
    assert os.listdir(used) == ["metrics.json"]


def test_explore_metrics_hold_int_counts_the_config_and_the_run_of_explore_explore(tmp_path, capsys):
    import jax

    from vanderer_jax import explore, pretrained
    from vanderer_jax.env import make_env

    out = tmp_path / "run"
    assert cli.main(["explore", "--town", "town02", "--method", "random", "--preset", "tiny", "--random-init",
                     "--calls", "2", "--seed", "1", "--out", str(out), "--no-progress"]) == 0
    assert WARP not in "".join(capsys.readouterr())
    m = json.loads((out / "metrics.json").read_text())
    for k in ("collisions", "policy_calls", "nonfinite_calls", "calls_done"):
        assert type(m[k]) is int, (k, m[k])
    assert m["policy_calls"] == m["calls_done"] == 2 and m["partial"] is False
    cfg = get_preset("tiny").replace(guidance={"strategy": "random"}, env={"town": "town02"})
    assert m["config"] == json.loads(json.dumps(dataclasses.asdict(cfg)))
    assert json.loads((out / "progress.json").read_text()) == {"calls_done": 2, "calls": 2}
    assert sorted(os.listdir(out)) == ["decisions.npz", "map.png", "metrics.json", "progress.json", "trajectory.npz"]
    # the CLI's own loop (which can stop on Ctrl-C) drives the same run as explore.explore
    params = pretrained.random_params(cfg, jax.random.key(1), "random")
    state, trace, _, _ = explore.explore(params, cfg, make_env("town02", cfg.env), jax.random.key(1), 2,
                                         progress=False)
    pos = np.load(out / "trajectory.npz")["positions"]
    np.testing.assert_allclose(pos[1:], np.asarray(trace.positions).reshape(-1, 2), atol=1e-4)
    assert m["area_m2"] == pytest.approx(explore.summarize(state, trace)["area_m2"])


def test_ctrl_c_before_the_first_call_leaves_only_a_partial_metrics_json(tmp_path, monkeypatch, capsys):
    from vanderer_jax import pretrained

    def interrupted(*args, **kw):  # Ctrl-C while the nets are being set up
        raise KeyboardInterrupt

    monkeypatch.setattr(pretrained, "random_params", interrupted)
    out = tmp_path / "run"
    assert cli.main(["explore", "--preset", "tiny", "--random-init", "--calls", "3", "--out", str(out),
                     "--no-progress"]) == 130
    err = capsys.readouterr().err
    assert err == f"interrupted after 0 of 3 calls; partial results in {out}/metrics.json\n"
    assert os.listdir(out) == ["metrics.json"]
    m = json.loads((out / "metrics.json").read_text())
    assert m["partial"] is True and m["calls_done"] == 0 and m["config"]["name"] == "tiny"


class _FakeState(NamedTuple):
    info: dict
    obs: dict


class _FakeEnv:
    def reset(self, key):
        return _FakeState({"pose": jnp.zeros(3)}, {"rgb": jnp.zeros((4, 4, 3))})

    def step(self, state, wp):
        return state


def test_explore_loop_ctrl_c_in_the_first_call_reports_no_call_done(monkeypatch):
    """A Ctrl-C during the first policy call (compilation) stops at once: nothing recorded."""
    import jax

    from vanderer_jax import guidance

    def interrupted_step(cfg, donate=False, env=None, **kw):
        def step(*args):
            raise KeyboardInterrupt
        return step

    monkeypatch.setattr(guidance, "make_guided_step", interrupted_step)
    monkeypatch.setattr(guidance, "init_memory", lambda params, cfg: None)
    got = explore_cli.explore_loop(None, get_preset("tiny"), _FakeEnv(), jax.random.key(0), 3, progress=False)
    assert got == (None, None, {}, [], 0, True)


def test_ctrl_c_anywhere_else_exits_130_with_one_line(monkeypatch, capsys):
    from vanderer_jax import list_cli

    def run(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(list_cli, "run", run)
    assert cli.main(["list"]) == 130
    assert capsys.readouterr().err == "vanderer list: interrupted\n"


def test_sigint_during_explore_writes_the_calls_done_and_exits_130(tmp_path):
    out = tmp_path / "run"
    calls = 20000
    argv = ["explore", "--preset", "tiny", "--random-init", "--calls", str(calls), "--out", str(out)]
    # `python -m vanderer_jax.cli ARGV`, with Python's SIGINT handler installed even where this
    # process runs as a shell's background job (SIGINT ignored, which a child inherits)
    script = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
              f"sys.argv = ['vanderer', *{argv!r}]; runpy.run_module('vanderer_jax.cli', run_name='__main__')")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=_env())
    try:
        t0 = time.time()
        while not (out / "progress.json").exists():  # written after the first call
            assert proc.poll() is None and time.time() - t0 < 240, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, stderr
    assert "Traceback" not in stderr and WARP not in stdout + stderr
    last = stderr.strip().replace("\r", "\n").splitlines()[-1]
    m = json.loads((out / "metrics.json").read_text())
    n = m["calls_done"]
    assert m["partial"] is True and 0 < n < calls and m["policy_calls"] == n
    assert last == f"interrupted after {n} of {calls} calls; partial results in {out}"
    substeps = get_preset("tiny").env.substeps
    assert np.load(out / "trajectory.npz")["positions"].shape == (1 + n * substeps, 2)
    assert np.load(out / "decisions.npz")["poses"].shape == (n, 3)


def test_a_run_that_fails_removes_the_folder_it_created(tmp_path, capsys):
    weights = tmp_path / "w"
    weights.mkdir()
    (weights / "vae.msgpack").write_bytes(b"not msgpack")
    out = tmp_path / "run"
    assert cli.main(["explore", "--preset", "tiny", "--weights", str(weights), "--calls", "2", "--out",
                     str(out), "--no-progress"]) == 2
    assert "vae.msgpack" in capsys.readouterr().err
    assert not out.exists()


def test_show_warns_about_a_pose_off_the_road_or_outside_the_town(tmp_path, capsys):
    from vanderer_jax.env import towns

    png, small = str(tmp_path / "t.png"), ["--size", "8", "--map-size", "64"]
    on_road = ",".join(f"{v:.4f}" for v in towns.get_town("town02").start_poses(0, 1)[0])
    assert cli.main(["show", "town02", "--out", png, "--pose", on_road, *small]) == 0
    assert capsys.readouterr().err == ""
    for pose, msg in (("1,1,0", "off the road"), ("-30,5,0", "outside town02")):
        assert cli.main(["show", "town02", "--out", png, f"--pose={pose}", *small]) == 0
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("vanderer show: warning: ") and msg in err, err


def test_warp_notice_is_silenced_and_other_output_kept():
    script = "from vanderer_jax import cli; cli.silence_warp_notice(); print('before'); import mujoco.mjx; print('after')"
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=_env(), timeout=120)
    assert res.returncode == 0, res.stderr
    assert WARP not in res.stdout + res.stderr and "mujoco_warp" not in res.stdout + res.stderr
    assert res.stdout.split() == ["before", "after"]
