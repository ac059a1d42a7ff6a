"""Faults and bad input (issue 28): ONE table, each row a fault and what it must give: a one-line
error naming the value and what is allowed, or a recorded fallback that keeps the run valid.

Tiny preset, random nets. The expensive pieces (nets, the jitted steps, the two real sweeps) are
built once, lazily, in the module-scoped `ctx` and shared by the rows. A NaN pixel cannot come in
(frames must be uint8), so a non-finite frame latent is injected with an encoder that returns NaN
for an all-white frame (`_nan_for_white`), active for the whole module (no other row shows one).
docs/failures.md lists the same faults.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import importlib.util
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax import atomic, guidance, pretrained, sweep
from vanderer_jax import weights as W
from vanderer_jax.config import get_preset
from vanderer_jax.env import controller as ctl
from vanderer_jax.train.checkpoint import save_params

TINY = get_preset("tiny")
S = TINY.vae.image_size
REPO = Path(__file__).resolve().parents[1]
NAN_CALL = 2  # the fake env's frame at this call is all white -> NaN latent
CALLS = 4


# --------------------------------------------------------------------------------------------
# harness


def _nan_for_white(real):
    """An encoder that diverges (NaN latent) on an all-white frame, as the real one would on a bad
    input it cannot represent; every other frame is encoded as usual."""

    def encode(params, cfg, frames):
        z = real(params, cfg, frames)
        white = jnp.all(frames == 255, axis=(-3, -2, -1))
        return jnp.where(white[:, None, None, None], jnp.nan, z)

    return encode


@flax.struct.dataclass
class _State:
    obs: dict
    info: dict
    metrics: dict


class PointEnv:
    """A stand-in for VandererEnv with its protocol and none of its cost: the car jumps to the
    plan's last tracked waypoint (the env's own rule for a non-finite plan: stay, `bad_action`),
    frames are a colour ramp of the position, and the frame of call NAN_CALL is all white."""

    town_names = ("town01",)
    num_towns = 1

    def __init__(self, cfg):
        self.cfg = cfg

    def _frame(self, pose, calls):
        v = (jnp.arange(S, dtype=jnp.float32)[:, None, None] * 3 + pose[0] * 7 + pose[1] * 5) % 200
        rgb = jnp.broadcast_to(v, (S, S, 3)).astype(jnp.uint8)
        return jnp.where(calls == NAN_CALL, jnp.uint8(255), rgb)

    def reset(self, rng, **_):
        pose = jnp.concatenate([jax.random.uniform(rng, (2,), minval=0.0, maxval=10.0), jnp.zeros(1)])
        n = self.cfg.substeps
        info = {"pose": pose, "substep_xy": jnp.broadcast_to(pose[:2], (n, 2)), "in_collision": jnp.array(False),
                "substep_contact": jnp.zeros((n,), bool), "bad_action": jnp.array(False),
                "calls": jnp.zeros((), jnp.int32)}
        z = jnp.zeros((), jnp.float32)
        metrics = {"area_m2": z, "path_length_m": z, "apl_m": z, "pf_percent": z, "contact_percent": z,
                   "collisions": z, "policy_calls": z}
        return _State({"rgb": self._frame(pose, 0)}, info, metrics)

    def step(self, state, wp):
        pose0 = state.info["pose"]
        w = jnp.asarray(wp, jnp.float32)[: self.cfg.exec_waypoints]
        finite = jnp.all(jnp.isfinite(w))
        end = jnp.where(finite, ctl.robot_to_world(pose0, w[-1]), pose0[:2])
        step = end - pose0[:2]
        yaw = jnp.where(jnp.linalg.norm(step) > 1e-3, jnp.arctan2(step[1], step[0]), pose0[2])
        pose = jnp.concatenate([end, yaw[None]])
        t = (jnp.arange(self.cfg.substeps, dtype=jnp.float32)[:, None] + 1) / self.cfg.substeps
        calls = state.info["calls"] + 1
        m = dict(state.metrics)
        m["path_length_m"] = m["path_length_m"] + jnp.linalg.norm(step)
        m["area_m2"] = m["path_length_m"] * 4.0
        m["policy_calls"] = m["policy_calls"] + 1
        info = {**state.info, "pose": pose, "substep_xy": pose0[:2] + t * step[None], "bad_action": ~finite,
                "calls": calls}
        return state.replace(obs={"rgb": self._frame(pose, calls)}, info=info, metrics=m)


def _nan(tree):
    return jax.tree.map(lambda x: jnp.full_like(x, jnp.nan), tree)


def _rgb(i):
    return jax.random.randint(jax.random.key(100 + i), (S, S, 3), 0, 250).astype(jnp.uint8)


WHITE = jnp.full((S, S, 3), 255, jnp.uint8)


class Ctx:
    """Shared, lazily built: nets, compiled steps, a weights folder, the real sweeps' results."""

    def __init__(self, root: Path):
        self.root = root

    @functools.cached_property
    def params(self):
        return pretrained.random_params(TINY, jax.random.key(0))

    def cfg(self, strategy):
        return TINY.replace(guidance={"strategy": strategy})

    @functools.lru_cache(maxsize=None)  # noqa: B019 - one per module, by design
    def step(self, strategy):
        return guidance.make_guided_step(self.cfg(strategy))  # compiles once per strategy

    def run(self, strategy, frames, params=None):
        """Drive the step over `frames`; -> (plans, infos, memories after each call)."""
        params = params or self.params
        step = self.step(strategy)
        mem = guidance.init_memory(params, self.cfg(strategy))
        out = []
        for i, f in enumerate(frames):
            wp, mem, info = step(params, f, mem, jax.random.key(i))
            out.append((np.asarray(wp), info, mem))
        return out

    @functools.cached_property
    def weights(self) -> Path:
        """A weights folder of the tiny nets, as the trainers write it."""
        d = self.root / "weights"
        p = self.params
        save_params(d / "vae.msgpack", p.vae, {"config": dataclasses.replace(TINY.vae, scale_factor=1.5),
                                                "scale_factor": 1.5})
        save_params(d / "policy.msgpack", p.policy, {"config": TINY.policy})
        save_params(d / "world_model.msgpack", p.world_model, {"config": TINY.world_model})
        save_params(d / "nomad.msgpack", p.nomad, {"config": TINY.nomad})
        return d

    def weights_copy(self, tmp: Path) -> Path:
        d = tmp / "w"
        shutil.copytree(self.weights, d)
        return d

    def sweep_env(self, monkeypatch):
        """run_sweep's knobs for the tests: the fake env, the shared nets instead of a new init."""
        monkeypatch.setattr(pretrained, "random_params", lambda cfg, key, strategy=None: self.params)
        return dict(random_init=True, progress=False, make_env=lambda town, cfg: PointEnv(cfg))

    @functools.cached_property
    def nan_frame_sweep(self):
        """One real sweep (vanderer, 4 calls, the frame of call 2 NaN) over a runs folder that holds
        a truncated result of this very run and a temp file left by a writer killed long ago."""
        out = self.root / "runs_nan"
        out.mkdir()
        spec = sweep.RunSpec("vanderer", "town01", 0)
        path = Path(sweep.result_path(str(out), spec))
        path.write_text('{"run_id": "vanderer_town01_s0", "metr')  # truncated by a crash
        stale = out / ".vanderer_town01_s1.json.k3x_9aqz.atomic.tmp"
        stale.write_text("{half")
        old = time.time() - 3600
        os.utime(stale, (old, old))
        logs = []
        with pytest.MonkeyPatch.context() as mp:
            kw = self.sweep_env(mp)
            mp.setattr("builtins.print", lambda *a, **k: logs.append(" ".join(map(str, a))))
            res = sweep.run_sweep([spec], TINY, str(out), CALLS, **kw)
        return {"res": res, "path": path, "stale": stale, "logs": logs, "file": json.loads(path.read_text())}

    @functools.cached_property
    def full_disk_sweep(self):
        """One real sweep (random, NaN policy weights, 2 seeds): the disk is full at the 2nd JSON."""
        out = self.root / "runs_full"
        specs = [sweep.RunSpec("random", "town01", s) for s in (0, 1)]
        real = sweep.atomic_write_json
        writes = []

        def full_disk(path, *a, **k):
            writes.append(path)
            if len(writes) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), path)
            return real(path, *a, **k)

        bad = self.params._replace(policy=_nan(self.params.policy))
        with pytest.MonkeyPatch.context() as mp:
            kw = self.sweep_env(mp)
            mp.setattr(pretrained, "random_params", lambda cfg, key, strategy=None: bad)
            mp.setattr(sweep, "atomic_write_json", full_disk)
            mp.setattr("builtins.print", lambda *a, **k: None)
            try:
                sweep.run_sweep(specs, TINY, str(out), 2, **kw)
                err = None
            except Exception as e:  # noqa: BLE001 - the row checks it
                err = e
        return {"err": err, "out": out, "specs": specs}


@pytest.fixture(scope="module")
def ctx(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        # the blocks' own name: every strategy's step encodes through guidance.blocks
        mp.setattr(guidance.blocks, "encode_frames", _nan_for_white(guidance.blocks.encode_frames))
        yield Ctx(tmp_path_factory.mktemp("faults"))


def _read_only(folder: Path, mp):
    """A read-only runs folder. Root ignores chmod, so there (and only there) creating a file in
    it fails as the file system would (EROFS)."""
    folder.mkdir(parents=True, exist_ok=True)
    if os.geteuid() != 0:
        folder.chmod(0o500)
        return
    real = tempfile.mkstemp

    def mkstemp(*a, dir=None, **k):
        if dir is not None and Path(dir).resolve() == folder.resolve():
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(folder))
        return real(*a, dir=dir, **k)

    mp.setattr(tempfile, "mkstemp", mkstemp)


def _common():
    spec = importlib.util.spec_from_file_location("_common_faults", REPO / "experiments" / "_common.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _edit_manifest(d: Path, name: str, fn: Callable[[dict], Any]):
    p = d / f"{name}.json"
    m = json.loads(p.read_text())
    fn(m)
    p.write_text(json.dumps(m))


def _load(d, strategy="vanderer", town=None, **kw):
    return pretrained.load_params(TINY.replace(guidance={"strategy": strategy}), strategy, town=town,
                                  weights_dir=str(d), **kw)


def _kill_mid_write(tmp: Path) -> Path:
    """A real writer SIGKILLed inside atomic_write: returns the temp file it left behind."""
    code = ("import sys, time; from vanderer_jax import atomic\n"
            "def slow(f):\n    f.write(b'{\"half'); f.flush(); print('writing', flush=True); time.sleep(60)\n"
            "atomic.atomic_write(sys.argv[1], slow)\n")
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp / "r.json")], stdout=subprocess.PIPE, env=env)
    assert p.stdout.readline().strip() == b"writing"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    left = [f for f in tmp.iterdir() if atomic.is_temp_name(f.name)]
    assert len(left) == 1 and not (tmp / "r.json").exists()
    return left[0]


# --------------------------------------------------------------------------------------------
# the table


def _that(ok, what=""):
    assert ok, what


class Err(NamedTuple):
    exc: type
    text: str  # regex the one-line message must match


class Ok(NamedTuple):
    fallback: str  # what is recorded / done instead (for the reader; docs/failures.md)
    check: Callable[[Any], None]


def _check_nan_frame_step(out):
    (w0, i0, m0), (w1, i1, m1), (w2, i2, m2), (w3, i3, m3) = out
    assert [bool(i.nonfinite_frame) for i in (i0, i1, i2, i3)] == [False, False, True, False]
    assert bool(i2.nonfinite) and int(m3.nonfinite_frames) == 1
    np.testing.assert_array_equal(np.asarray(m2.context), np.asarray(m1.context))  # previous context kept
    assert int(m1.valid.sum()) == 1 and int(m2.valid.sum()) == 1  # call 2 would have inserted: skipped
    assert all(np.isfinite(w).all() for w in (w0, w1, w2, w3))
    assert all(bool(jnp.all(jnp.isfinite(m.database))) and bool(jnp.all(jnp.isfinite(m.context)))
               for m in (m2, m3))


def _check_first_frame_nan(out):
    (w0, i0, m0), (w1, i1, m1) = out
    assert bool(i0.nonfinite_frame) and not bool(m0.has_context) and int(m0.valid.sum()) == 0
    assert np.isfinite(w0).all() and np.isfinite(w1).all()
    assert bool(m1.has_context) and not bool(i1.nonfinite_frame) and int(m1.nonfinite_frames) == 1


def _check_stop(out):
    for wp, info, mem in out:
        assert bool(info.nonfinite)
        np.testing.assert_array_equal(wp, 0.0)  # a stop: the car brakes where it is


def _check_sweep_metrics(d):
    m = d["file"]["metrics"]
    assert m["nonfinite_frames"] == 1 and m["nonfinite_calls"] >= 1 and m["bad_action"] == 0
    assert np.isfinite(np.asarray(d["file"]["trace"]["positions"], float)).all()
    assert m["path_length_m"] > 0 and np.isfinite(m["area_m2"])


def _check_full_disk(d):
    err, out, (s0, s1) = d["err"], d["out"], d["specs"]
    assert isinstance(err, sweep.SweepWriteError) and err.errno == errno.ENOSPC
    msg = str(err)
    assert "\n" not in msg and str(out) in msg and "s1" in msg and "kept" in msg
    kept = json.loads(Path(sweep.result_path(str(out), s0)).read_text())  # the finished run is kept
    assert kept["run_id"] == s0.run_id
    assert not os.path.exists(sweep.result_path(str(out), s1))
    assert not [f for f in os.listdir(out) if atomic.is_temp_name(f)]
    assert sweep.pending([s0, s1], str(out), False, log=lambda *_: None) == [s1]  # a rerun does the rest


def _check_nan_policy_sweep(d):
    kept = json.loads(Path(sweep.result_path(str(d["out"]), d["specs"][0])).read_text())
    m = kept["metrics"]
    assert m["nonfinite_calls"] == 2 and m["bad_action"] == 0 and m["nonfinite_frames"] == 0
    assert m["path_length_m"] == 0.0  # stopped, instead of NaN waypoints
    assert np.isfinite(np.asarray(kept["trace"]["positions"], float)).all()


def _pending_unreadable(content: str):
    def run(ctx, tmp, mp):
        spec = sweep.RunSpec("random", "town01", 0)
        Path(sweep.result_path(str(tmp), spec)).write_text(content)
        logs = []
        todo = sweep.pending([spec], str(tmp), False, current=lambda s: ({}, "w"), num_calls=2, log=logs.append)
        return todo, logs, spec

    return run


def _check_rerun_with_one_line(r):
    todo, logs, spec = r
    assert todo == [spec]
    assert len(logs) == 1 and "\n" not in logs[0] and f"{spec.run_id}.json" in logs[0] and "not done" in logs[0]


def _report_only(ctx, tmp, mp):
    c = _common()
    runs = tmp / "runs"
    runs.mkdir()
    good = {"run_id": "random_town01_s0", "method": "random", "metrics": {"area_m2": 1.0}}
    (runs / "random_town01_s0.json").write_text(json.dumps(good))
    (runs / "random_town01_s1.json").write_text('{"run_id": "rand')
    args = c.parser("t").parse_args(["--preset", "tiny", "--towns", "town01", "--seeds", "0,1",
                                     "--runs", str(runs), "--report-only"])
    logs = []
    mp.setattr("builtins.print", lambda *a, **k: logs.append(" ".join(map(str, a))))
    return c.sweep(args, [("random", None)]), logs


def _check_report_only(r):
    res, logs = r
    assert [x["run_id"] for x in res] == ["random_town01_s0"]
    assert len(logs) == 1 and "random_town01_s1.json" in logs[0]


def _stale_tmp(ctx, tmp, mp):
    old, fresh = tmp / ".x_s0.json.ab12cd34.atomic.tmp", tmp / ".x_s1.json.zz12cd34.atomic.tmp"
    legacy, mine = tmp / ".x_s2.json.q1w2e3r4.tmp", tmp / "notes.tmp"
    for f in (old, fresh, legacy, mine):
        f.write_text("{")
    t = time.time() - 3600
    for f in (old, legacy, mine):
        os.utime(f, (t, t))
    logs = []
    sweep.pending([], str(tmp), False, log=logs.append, clean_before=time.time())
    return {f.name: f.exists() for f in (old, fresh, legacy, mine)}, logs


def _check_stale_tmp(r):
    exists, logs = r
    # the leftovers go; a write in flight (fresh) and files that are not atomic temps stay
    assert exists == {".x_s0.json.ab12cd34.atomic.tmp": False, ".x_s1.json.zz12cd34.atomic.tmp": True,
                      ".x_s2.json.q1w2e3r4.tmp": False, "notes.tmp": True}
    assert len(logs) == 1 and "stale temp" in logs[0]


def _sigkill_tmp(ctx, tmp, mp):
    left = _kill_mid_write(tmp)
    t = time.time() - 600  # the killed sweep ran earlier than the one that starts now
    os.utime(left, (t, t))
    sweep.pending([], str(tmp), False, log=lambda *_: None)
    return left


def _bad_action_count(ctx, tmp, mp):
    env = sweep._CountBadActions(PointEnv(TINY.env))
    s = env.reset(jax.random.key(0))
    for wp in (jnp.full((8, 2), jnp.nan), jnp.ones((8, 2)), jnp.full((8, 2), jnp.inf)):
        s = env.step(s, wp)
    return s


def _vae_other_config(m):
    m["config"]["image_size"] = 64  # the same parameter tree: only the config tells


ROWS: list[tuple[str, Callable, Err | Ok]] = [
    # --- frames at the step (static checks at trace time)
    ("frame float32 in [0, 255]",
     lambda c, t, mp: c.step("vanderer")(c.params, _rgb(0).astype(jnp.float32),
                                          guidance.init_memory(c.params, TINY), jax.random.key(0)),
     Err(ValueError, r"frames must be uint8 RGB \(0-255\), got dtype float32")),
    ("frame int32",
     lambda c, t, mp: c.step("vanderer")(c.params, _rgb(0).astype(jnp.int32),
                                          guidance.init_memory(c.params, TINY), jax.random.key(0)),
     Err(ValueError, r"frames must be uint8 RGB.*got dtype int32")),
    ("frame bool",
     lambda c, t, mp: c.step("random")(c.params, _rgb(0) > 100, guidance.init_memory(c.params, c.cfg("random")),
                                        jax.random.key(0)),
     Err(ValueError, r"frames must be uint8 RGB.*got dtype bool")),
    ("frame with a NaN pixel (float)",
     lambda c, t, mp: c.step("vanderer")(c.params, _rgb(0).astype(jnp.float32).at[3, 3, 0].set(jnp.nan),
                                          guidance.init_memory(c.params, TINY), jax.random.key(0)),
     Err(ValueError, r"frames must be uint8 RGB.*float32")),
    ("context window of float frames (nomad)",
     lambda c, t, mp: c.step("nomad")(c.params, jnp.zeros((4, S, S, 3), jnp.float32),
                                       guidance.init_memory(c.params, c.cfg("nomad")), jax.random.key(0)),
     Err(ValueError, r"frames must be uint8 RGB.*float32")),
    ("frame of another size",
     lambda c, t, mp: c.step("vanderer")(c.params, jnp.zeros((2 * S, 2 * S, 3), jnp.uint8),
                                          guidance.init_memory(c.params, TINY), jax.random.key(0)),
     Err(ValueError, r"frames must have shape \(\.\.\., 32, 32, 3\)")),
    ("memory built for another db_capacity",
     lambda c, t, mp: c.step("vanderer")(c.params, _rgb(0), guidance.init_memory(
         c.params, TINY.replace(guidance={"db_capacity": 16})), jax.random.key(0)),
     Err(ValueError, r"memory.database must have shape .*db_capacity=8.*got \(16, 4, 4, 4\)")),
    # --- non-finite values inside a run: recorded fallbacks
    ("NaN frame latent at call 2 (vanderer)",
     lambda c, t, mp: c.run("vanderer", [_rgb(0), _rgb(1), WHITE, _rgb(3)]),
     Ok("previous context kept, no database insert, finite plan; nonfinite_frame, nonfinite_frames = 1",
        _check_nan_frame_step)),
    ("NaN frame latent at the first call (vanderer)",
     lambda c, t, mp: c.run("vanderer", [WHITE, _rgb(1)]),
     Ok("plans from a blank context, cache stays empty so the next frame fills it", _check_first_frame_nan)),
    ("all-NaN VAE weights (past the loader)",
     lambda c, t, mp: c.run("vanderer", [_rgb(0), _rgb(1)], c.params._replace(vae=_nan(c.params.vae))),
     Ok("every frame counted, database stays empty, plan finite",
        lambda out: _that(int(out[-1][2].nonfinite_frames) == 2 and int(out[-1][2].valid.sum()) == 0
                          and all(np.isfinite(w).all() for w, _, _ in out)))),
    ("NaN policy weights, strategy random",
     lambda c, t, mp: c.run("random", [_rgb(0), _rgb(1)], c.params._replace(policy=_nan(c.params.policy))),
     Ok("plan -> stop (zeros), nonfinite set", _check_stop)),
    ("NaN NoMaD weights, strategy nomad",
     lambda c, t, mp: c.run("nomad", [_rgb(0), _rgb(1)], c.params._replace(nomad=_nan(c.params.nomad))),
     Ok("plan -> stop (zeros; else its first finite sample), nonfinite set", _check_stop)),
    ("NaN world-model weights, strategy vanderer",
     lambda c, t, mp: c.run("vanderer", [_rgb(0)], c.params._replace(world_model=_nan(c.params.world_model))),
     Ok("scores ignored, distribution unchanged, plan finite",
        lambda out: _that(bool(out[0][1].nonfinite) and not bool(out[0][1].guided)
                          and np.isfinite(out[0][0]).all()))),
    ("env given NaN / inf waypoints (counted by the sweep)", _bad_action_count,
     Ok("car stays, bad_action counted", lambda s: _that(int(s.info["bad_actions"]) == 2, s.info))),
    # --- configs
    ("num_candidates=4.5", lambda c, t, mp: TINY.replace(guidance={"num_candidates": 4.5}),
     Err(ValueError, r"GuidanceConfig.num_candidates must be an int, got 4.5")),
    ("cem_iters=True", lambda c, t, mp: TINY.replace(guidance={"cem_iters": True}),
     Err(ValueError, r"GuidanceConfig.cem_iters must be an int, got True")),
    ("nomad_samples=0", lambda c, t, mp: TINY.replace(guidance={"nomad_samples": 0}),
     Err(ValueError, r"GuidanceConfig.nomad_samples must be > 0, got 0")),
    ("rnd_steps=-1", lambda c, t, mp: TINY.replace(guidance={"rnd_steps": -1}),
     Err(ValueError, r"GuidanceConfig.rnd_steps must be > 0, got -1")),
    ("rnd_lr=-1", lambda c, t, mp: TINY.replace(guidance={"rnd_lr": -1.0}),
     Err(ValueError, r"GuidanceConfig.rnd_lr must be > 0, got -1.0")),
    ("sim_dt=1e9", lambda c, t, mp: TINY.replace(env={"sim_dt": 1e9}),
     Err(ValueError, r"EnvConfig.sim_dt must be in \(0, 1\] seconds, got 1000000000.0")),
    ("policy vs world-model context frames", lambda c, t, mp: TINY.replace(world_model={"context_frames": 3}),
     Err(ValueError, r"policy.context_frames=4 must equal world_model.context_frames=3")),
    ("env vs VAE image size", lambda c, t, mp: TINY.replace(env={"image_size": 64}),
     Err(ValueError, r"env.image_size=64 must equal vae.image_size=32")),
    ("rollout_stride that does not divide H", lambda c, t, mp: TINY.replace(guidance={"rollout_stride": 3}),
     Err(ValueError, r"guidance.rollout_stride=3 must divide policy.horizon=8")),
    ("run_sweep(num_calls=0)",
     lambda c, t, mp: sweep.run_sweep([sweep.RunSpec("random", "town01", 0)], TINY, str(t), 0, random_init=True),
     Err(ValueError, r"run_sweep: num_calls must be an int >= 1 .*got 0")),
    ("table1.py --calls 0",
     lambda c, t, mp: _common().sweep(_common().parser("t").parse_args(["--calls", "0", "--runs", str(t)]),
                                      [("random", None)]),
     Err(SystemExit, r"--calls must be >= 1 .*got 0")),
    # --- weights
    ("town typo in load_params", lambda c, t, mp: _load(c.weights, town="Town01"),
     Err(ValueError, r"unknown town 'Town01'; valid towns: town01, town02, town03, town04, town05")),
    ("town typo in load_weights",
     lambda c, t, mp: W.load_weights("policy", pretrained.param_templates(TINY, "random").policy,
                                     town="town1", weights_dir=c.weights),
     Err(ValueError, r"unknown town 'town1'; valid towns")),
    ("VAE trained with another config",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "vae", _vae_other_config), _load(d)),
     Err(ValueError, r"vae.msgpack was trained with a different config: image_size: file has 64, expected 32")),
    ("VAE scale_factor missing",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "vae", lambda m: (m.pop("scale_factor"),
                                                                               m["config"].pop("scale_factor"))),
                       _load(d)),
     Err(ValueError, r"vae.json of the VAE weights records no usable scale_factor \(got None\)")),
    ("VAE scale_factor zero",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "vae", lambda m: (m.update(scale_factor=0),
                                                                               m["config"].update(scale_factor=0))),
                       _load(d)),
     Err(ValueError, r"no usable scale_factor \(got 0\); it must be a number > 0")),
    ("sha256 missing",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "policy", lambda m: m.pop("sha256")), _load(d)),
     Err(ValueError, r"policy.json of weights file .*policy.msgpack records no sha256 \(got None\)")),
    ("sha256 null",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "world_model", lambda m: m.update(sha256=None)),
                       _load(d)),
     Err(ValueError, r"world_model.json of weights file .* records no sha256 \(got None\)")),
    ("sha256 missing, opted out (require_hash=False)",
     lambda c, t, mp: (_edit_manifest(d := c.weights_copy(t), "policy", lambda m: m.pop("sha256")),
                       _load(d, require_hash=False))[1],
     Ok("loads: the caller asked for it", lambda r: _that(r[1].vae.scale_factor == 1.5, r[1].vae))),
    ("all-NaN weights (valid hash)",
     lambda c, t, mp: (save_params((d := c.weights_copy(t)) / "policy.msgpack", _nan(c.params.policy),
                                   {"config": TINY.policy}), _load(d)),
     Err(ValueError, r"policy.msgpack: parameter .* holds \d+ of \d+ non-finite values \(NaN/inf\); refusing")),
    ("manifest that is not JSON",
     lambda c, t, mp: ((d := c.weights_copy(t)).joinpath("vae.json").write_text('{"sha256": "ab'), _load(d)),
     Err(ValueError, r"the manifest .*vae.json of weights file .*vae.msgpack is not valid JSON")),
    ("weights folder with one file missing",
     lambda c, t, mp: ((d := c.weights_copy(t)).joinpath("world_model.msgpack").unlink(), _load(d)),
     Err(FileNotFoundError, r"no weights file for 'world_model': tried .*world_model.msgpack")),
    ("weights file without its manifest",
     lambda c, t, mp: ((d := c.weights_copy(t)).joinpath("policy.json").unlink(), _load(d, "random")),
     Err(ValueError, r"policy.msgpack has no manifest .*policy.json")),
    ("fine-tune missing for a real town",
     lambda c, t, mp: _load(c.weights, "random", town="town03")[2]["policy"]["file"],
     Ok("the base weights (by design; only a typo is an error)",
        lambda f: _that(f == "policy.msgpack", f))),
    # --- sweeps and their files
    ("truncated result JSON", _pending_unreadable('{"run_id": "random_town01_s0", "metr'),
     Ok("one line naming the file, run counted as not done", _check_rerun_with_one_line)),
    ("empty result JSON", _pending_unreadable(""),
     Ok("one line naming the file, run counted as not done", _check_rerun_with_one_line)),
    ("result JSON that is not an object", _pending_unreadable("[1, 2]"),
     Ok("one line naming the file, run counted as not done", _check_rerun_with_one_line)),
    ("truncated result JSON, --report-only", _report_only,
     Ok("skipped with one line naming it; the table is built from the rest", _check_report_only)),
    ("stale atomic-write temp files", _stale_tmp,
     Ok("removed by pending (older than the sweep's start); fresh ones and other files stay", _check_stale_tmp)),
    ("SIGKILL inside an atomic write", _sigkill_tmp,
     Ok("the temp file it left is removed by the next sweep", lambda left: _that(not left.exists(), left))),
    ("sweep over a folder with a truncated JSON", lambda c, t, mp: c.nan_frame_sweep,
     Ok("the run is redone and finishes", lambda d: _that(d["file"]["run_id"] == "vanderer_town01_s0"
                                                         and len(d["res"]) == 1 and d["file"]["policy_calls"] == CALLS
                                                         and any("not done" in x for x in d["logs"]), d["logs"]))),
    ("sweep over a folder with a SIGKILL leftover", lambda c, t, mp: c.nan_frame_sweep,
     Ok("the leftover temp file is removed", lambda d: _that(not d["stale"].exists(), d["stale"]))),
    ("sweep run with one NaN frame", lambda c, t, mp: c.nan_frame_sweep,
     Ok("finite positions; metrics nonfinite_frames = 1, nonfinite_calls, bad_action = 0", _check_sweep_metrics)),
    ("disk full at the 2nd result of a sweep", lambda c, t, mp: c.full_disk_sweep,
     Ok("SweepWriteError naming the folder (one line); finished runs kept, the rest pending", _check_full_disk)),
    ("sweep with NaN policy weights (random)", lambda c, t, mp: c.full_disk_sweep,
     Ok("every call stops; nonfinite_calls = calls in the JSON", _check_nan_policy_sweep)),
    ("read-only runs folder",
     lambda c, t, mp: (_read_only(t / "ro", mp),
                       sweep.run_sweep([sweep.RunSpec("random", "town01", 0)], TINY, str(t / "ro"), 2,
                                       **c.sweep_env(mp))),
     Err(sweep.SweepWriteError, r"sweep: cannot write to the runs folder .*ro \(.*\); nothing was run")),
]


@pytest.mark.parametrize("fault,action,expect", ROWS, ids=[r[0] for r in ROWS])
def test_fault(ctx, tmp_path, monkeypatch, fault, action, expect):
    if isinstance(expect, Err):
        with pytest.raises(expect.exc) as e:
            action(ctx, tmp_path, monkeypatch)
        msg = str(e.value.code if isinstance(e.value, SystemExit) else e.value)
        assert "\n" not in msg, f"{fault}: the error must be one line: {msg!r}"
        assert re.search(expect.text, msg), f"{fault}: {msg!r} does not match {expect.text!r}"
    else:
        expect.check(action(ctx, tmp_path, monkeypatch))

