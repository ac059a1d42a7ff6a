"""Trainers: the generic loop (schedule, resume), each net's few steps, packing, the device script."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vanderer_jax.config import get_preset
from vanderer_jax.data import dataset as ds
from vanderer_jax.env.towns import TOWN_NAMES
from vanderer_jax.train import trainers as tr

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = get_preset("tiny")
TC = tr.TrainConfig(batch_size=8, steps_per_call=5, eval_batches=2, lr=1e-3, ckpt_every_s=1e9)


# ----------------------------------------------------------------------------- the loop, with a stand-in loss


def _regression_task():
    """Linear regression y = x @ w* as a stand-in net: cheap to compile, loss must fall."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(512, 4)).astype(np.float32)
    w = rng.normal(size=(4, 2)).astype(np.float32)
    data = {"x": jnp.asarray(x), "y": jnp.asarray(x @ w)}
    params = {"w": jnp.zeros((4, 2)), "b": jnp.zeros((2,))}

    def loss_fn(p, batch, key):
        xb, yb = batch
        l = jnp.mean((xb @ p["w"] + p["b"] - yb) ** 2)
        return l, {"loss": l}

    def sample_fn(d, key):
        i = jax.random.randint(key, (16,), 0, d["x"].shape[0])
        return d["x"][i], d["y"][i]

    return params, loss_fn, sample_fn, data


def test_fit_reduces_a_stand_in_loss_and_logs(tmp_path):
    params, lf, sf, data = _regression_task()
    log = str(tmp_path / "log.jsonl")
    tc = dataclasses.replace(TC, lr=0.05, ema_decay=0.9)
    r = tr.fit("reg", params, lf, sf, data, tc, steps=200, val_data=data, log_path=log, progress=False)
    assert r.step == 200 and r.steps_this_run == 200 and r.stopped_by == "steps"
    assert r.history[-1]["loss"] < 0.05 * r.history[0]["loss"]
    assert r.val_loss < 0.05 and np.isfinite(r.final_loss)
    rows = [json.loads(l) for l in open(log)]
    assert len(rows) == 40 and rows[-1]["step"] == 200 and rows[0]["net"] == "reg"
    # warm-up then cosine decay
    lrs = [row["lr"] for row in rows]
    assert lrs[0] < lrs[1] and lrs[-1] < 0.2 * max(lrs)
    png = tr.plot_curves(log, str(tmp_path / "c.png"))
    assert png and os.path.getsize(png) > 1000


def test_fit_with_a_time_budget_stops_in_time():
    import time

    params, lf, sf, data = _regression_task()
    t = time.time()
    r = tr.fit("reg", params, lf, sf, data, TC, budget_s=1.5, progress=False)
    assert r.stopped_by == "budget" and r.step >= 5
    assert time.time() - t < 1.5 + r.compile_s + 2.0


def test_checkpoint_resume_continues_the_step_count(tmp_path):
    params, lf, sf, data = _regression_task()
    ck = str(tmp_path / "reg.ckpt.msgpack")
    a = tr.fit("reg", params, lf, sf, data, TC, steps=40, stop_at=20, ckpt_path=ck, progress=False)
    assert a.step == 20 and a.stopped_by == "stop_at" and os.path.exists(ck)
    b = tr.fit("reg", params, lf, sf, data, TC, steps=40, ckpt_path=ck, progress=False)
    assert b.step == 40 and b.steps_this_run == 20
    # same result as one uninterrupted run of 40 steps (same keys, same schedule)
    c = tr.fit("reg", params, lf, sf, data, TC, steps=40, progress=False)
    for k in ("w", "b"):
        np.testing.assert_allclose(np.asarray(b.raw_params[k]), np.asarray(c.raw_params[k]), rtol=1e-5, atol=1e-6)
    d = tr.fit("reg", params, lf, sf, data, TC, steps=40, ckpt_path=ck, resume=False, progress=False)
    assert d.steps_this_run == 40


def test_lr_schedule():
    tc = tr.TrainConfig(lr=1.0, final_lr_frac=0.1)
    assert tr.lr_at(0.0, tc, 0.1) == 0.0
    assert tr.lr_at(0.1, tc, 0.1) == pytest.approx(1.0)
    assert tr.lr_at(1.0, tc, 0.1) == pytest.approx(0.1)
    assert 0.1 < tr.lr_at(0.55, tc, 0.1) < 1.0


def test_fit_rejects_bad_lengths():
    params, lf, sf, data = _regression_task()
    with pytest.raises(ValueError, match="steps or budget_s"):
        tr.fit("reg", params, lf, sf, data, TC, progress=False)
    with pytest.raises(ValueError, match="steps must be > 0"):
        tr.fit("reg", params, lf, sf, data, TC, steps=0, progress=False)


# ----------------------------------------------------------------------------- packing


def test_int8_deltas_and_stored_dtype_round_trip():
    rng = np.random.default_rng(0)
    base = {"a": {"w": rng.normal(size=(16, 8)).astype(np.float32)}, "n": np.arange(3)}
    ft = {"a": {"w": base["a"]["w"] + 1e-3 * rng.normal(size=(16, 8)).astype(np.float32)}, "n": np.arange(3)}
    fbase = {"a": base["a"]}
    fft = {"a": ft["a"]}
    q = tr.quantize_delta(fft, fbase)
    assert q["q"]["a"]["w"].dtype == np.int8
    rec = tr.dequantize_delta(tr.from_msgpack(tr.to_msgpack(q)), fbase)
    err = np.abs(rec["a"]["w"] - fft["a"]["w"]).max()
    assert err <= np.abs(fft["a"]["w"] - fbase["a"]["w"]).max() / 127 * 0.51 + 1e-7
    st = tr.params_as_stored(base, "float16")
    assert st["a"]["w"].dtype == np.float16 and st["n"].dtype == base["n"].dtype


# ----------------------------------------------------------------------------- the nets, a few steps each


@pytest.fixture(scope="module")
def synth():
    fr, po, dr, st = ds.synthetic_drives(4, 20, 32, seed=1)
    return fr, po, ds.window_index(dr, st, 4, 8)


def _finite_and_not_worse(r):
    losses = [h["loss"] for h in r.history]
    assert all(np.isfinite(losses))
    assert np.mean(losses[-2:]) <= 1.5 * losses[0]


def test_vae_trainer_few_steps(synth):
    fr, _, _ = synth
    p, lf, sf, data = tr.vae_task(TINY.vae, fr, jax.random.PRNGKey(0), TC)
    r = tr.fit("vae", p, lf, sf, data, TC, steps=10, progress=False)
    _finite_and_not_worse(r)
    assert r.history[-1]["loss"] < r.history[0]["loss"]


def test_policy_trainer_few_steps(synth):
    fr, po, idx = synth
    lat = np.random.default_rng(0).normal(size=(fr.shape[0],) + TINY.vae.latent_shape).astype(np.float32)
    p, lf, sf = tr.policy_task(TINY.policy, TINY.vae.latent_shape, jax.random.PRNGKey(0), TC)
    r = tr.fit("policy", p, lf, sf, tr.window_data(lat, po, idx), TC, steps=10, progress=False)
    _finite_and_not_worse(r)
    # label windows equal to the driven poses train the same net; other labels another one
    n = po.shape[0]
    driven = po[np.minimum(np.arange(n)[:, None] + np.arange(9)[None], n - 1)]
    same = tr.fit("policy", p, lf, sf, tr.window_data(lat, po, idx, futures=driven), TC, steps=10, progress=False)
    moved = driven.copy()
    moved[:, 1:, 1] += 0.5
    other = tr.fit("policy", p, lf, sf, tr.window_data(lat, po, idx, futures=moved), TC, steps=10, progress=False)
    leaves = lambda r_: jax.tree.leaves(r_.params)  # noqa: E731
    assert all(np.array_equal(a, b) for a, b in zip(leaves(r), leaves(same)))
    assert not all(np.array_equal(a, b) for a, b in zip(leaves(r), leaves(other)))


def test_frozen_context_trains_the_denoiser_alone(tmp_path):
    from vanderer_jax import policy

    cfg, ls = TINY.policy, TINY.vae.latent_shape
    data = str(tmp_path / "data")
    ds.write_synthetic(data, ["town01", "town02"], 4, 24, 32, all_towns=list(TOWN_NAMES))
    train, val = ds.load_expert_data(data, split="train"), ds.load_expert_data(data, split="val")
    rng = np.random.default_rng(0)
    lat = rng.normal(size=(len(train),) + ls).astype(np.float32)
    lat_val = rng.normal(size=(len(val),) + ls).astype(np.float32)
    init = policy.init_policy(jax.random.PRNGKey(0), cfg, ls)
    # the precomputed encodings are the encoder's own, window by window (chunks padded and cut)
    idx = ds.window_index(train.drive, train.step, cfg.context_frames, cfg.horizon)
    feat = tr.context_features("policy", cfg, init, lat, idx, chunk=7)
    direct = policy.encode_context(init, cfg, lat[idx[:, None] + np.arange(-(cfg.context_frames - 1), 1)])
    np.testing.assert_allclose(feat[idx], np.asarray(direct), rtol=1e-5, atol=1e-5)
    r = tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, init=init, tc=TC, steps=10,
                            progress=False, freeze_context=True)
    same = lambda a, b: all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))  # noqa: E731
    assert same(r.params.context, init.context) and not same(r.params.unet, init.unet)
    assert r.info["frozen_context"] and r.info["steps"] == 10 and np.isfinite(r.info["val_loss"])
    # its evaluator reads the denoiser (the encodings are the frozen encoder's)
    assert r.evaluate(r.params) == r.info["val_loss"]
    with pytest.raises(ValueError, match="needs init"):
        tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, tc=TC, steps=5, progress=False,
                            freeze_context=True)
    # windows that are no frames of the data (augment.perturbed_features) train beside them, per town too
    h = cfg.horizon
    fut = np.asarray(train.poses)[np.minimum(np.arange(len(train))[:, None] + np.arange(h + 1), len(train) - 1)]
    extra = {"features": rng.normal(size=(6, feat.shape[1])).astype(np.float32),
             "futures": fut[idx[:6]], "town": np.array([0, 0, 0, 1, 1, 1])}
    r2 = tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, init=init, tc=TC, steps=4,
                             progress=False, freeze_context=True, futures_train=fut, extra_train=extra)
    assert r2.info["extra_windows"] == 6 and r2.info["windows"] == idx.size + 6
    # a town's fine-tune takes that town's windows only; "repeat" draws each R times as often
    # (both trainers append them with `_append_windows`)
    base = tr.window_data(feat, train.poses, idx)
    _, w3 = tr._append_windows(base, idx, train, extra, "town02", fut)
    assert w3.size == idx.size + 3 and np.all(w3[idx.size:] == len(train) + np.arange(3, 6))
    _, w4 = tr._append_windows(base, idx, train, {**extra, "repeat": 3}, None, fut)
    assert w4.size == idx.size + 18 and np.array_equal(w4[idx.size:], np.tile(len(train) + np.arange(6), 3))
    with pytest.raises(ValueError, match="'latents'"):
        tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, init=init, tc=TC, steps=2,
                            progress=False, futures_train=fut, extra_train=extra)
    # the full trainer takes the windows' context latents: C rows each, the index at the last
    c = cfg.context_frames
    lat_extra = {**extra, "latents": rng.normal(size=(6, c) + ls).astype(np.float32)}
    del lat_extra["features"]
    data, widx = tr._append_windows(tr.window_data(lat, train.poses, idx), idx, train, lat_extra, None, fut)
    assert widx.size == idx.size + 6 and np.all(widx[idx.size:] == len(train) + c * np.arange(6) + c - 1)
    ctx = np.asarray(ds._gather_context(data["obs"], widx[idx.size:], c))
    np.testing.assert_array_equal(ctx, lat_extra["latents"])
    np.testing.assert_array_equal(np.asarray(data["futures"])[widx[idx.size:]], extra["futures"])
    r5 = tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, tc=TC, steps=2, progress=False,
                             futures_train=fut, extra_train=lat_extra)
    assert r5.info["extra_windows"] == 6
    # window_repeat draws a frame's window that many times as often (--junction-repeat)
    rep = np.ones(len(train), np.int32)
    rep[idx[:4]] = 3
    r6 = tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, tc=TC, steps=2, progress=False,
                             futures_train=fut, window_repeat=rep, extra_train=lat_extra)
    assert r6.info["windows"] == idx.size + 8 + 6 and r6.info["extra_windows"] == 6
    # the frozen-context trainer repeats them alike (scripts/cpu_train.py --junction-repeat)
    r7 = tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, init=init, tc=TC, steps=2,
                             progress=False, freeze_context=True, futures_train=fut, window_repeat=rep,
                             extra_train=extra)
    assert r7.info["windows"] == idx.size + 8 + 6 and r7.info["extra_windows"] == 6
    for frozen in (False, True):
        for bad in (rep[:-1], np.zeros(len(train), np.int32)):
            with pytest.raises(ValueError, match="window_repeat"):
                tr.train_policy_net("policy", train, val, lat, lat_val, cfg, ls, init=init, tc=TC, steps=1,
                                    progress=False, window_repeat=bad, freeze_context=frozen)


def test_world_model_trainer_few_steps(synth):
    fr, po, idx = synth
    lat = np.random.default_rng(0).normal(size=(fr.shape[0],) + TINY.vae.latent_shape).astype(np.float32)
    p, lf, sf = tr.world_model_task(TINY.world_model, TINY.vae.latent_shape, jax.random.PRNGKey(0), TC)
    r = tr.fit("wm", p, lf, sf, tr.window_data(lat, po, idx), TC, steps=10, progress=False)
    _finite_and_not_worse(r)


@pytest.mark.slow
def test_nomad_trainer_few_steps(synth):
    fr, po, idx = synth
    p, lf, sf = tr.nomad_task(TINY.nomad, jax.random.PRNGKey(0), TC)
    r = tr.fit("nomad", p, lf, sf, tr.window_data(fr, po, idx), TC, steps=5, progress=False)
    _finite_and_not_worse(r)


# ----------------------------------------------------------------------------- the device script, tiny, on CPU


def _device_run(tmp_path, stages, extra=()):
    data = str(tmp_path / "data")
    ds.write_synthetic(data, ["town01", "town02"], 4, 24, 32, all_towns=list(TOWN_NAMES))
    out = str(tmp_path / "out")
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "device_train.py"), "--preset", "tiny",
           "--budget-s", "400", "--max-steps", "10", "--data", data, "--out", out,
           "--towns", "town01,town02", "--stages", stages, *extra]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-3000:]
    return out, p.stdout


@pytest.mark.slow
def test_device_script_tiny_outputs_load(tmp_path):
    out, stdout = _device_run(tmp_path, "vae,policy,world_model")
    files = sorted(os.listdir(out))
    assert {"vae.msgpack", "policy.msgpack", "policy_towns.msgpack", "world_model.msgpack", "manifest.json",
            "train_log.jsonl"} <= set(files)
    assert len(files) <= 8 and all(os.path.getsize(os.path.join(out, f)) < 16 * 2 ** 20 for f in files)
    man = json.load(open(os.path.join(out, "manifest.json")))
    assert man["done"] and man["nets"]["vae"]["scale_factor"] > 0
    for k in ("vae", "policy", "policy_town01", "policy_town02", "world_model"):
        n = man["nets"][k]
        assert n["data_hash"] and n["town_hash"] and n["device"] and n["steps"] > 0
        assert np.isfinite(n["final_loss"])
    for stage in ("vae", "encode", "policy", "policy_ft", "world_model"):
        assert stage in man["stages"]
    assert "vae:" in stdout and "policy_ft" in stdout
    # unpack into a weights folder; every file loads into its preset's template with its config
    wdir = str(tmp_path / "weights")
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    try:
        import device_train
    finally:
        sys.path.pop(0)
    names = device_train.unpack(out, wdir)
    assert set(names) == {"vae", "policy", "policy_town01", "policy_town02", "world_model"}
    from vanderer_jax import pretrained

    params, cfg, mans = pretrained.load_params(TINY, "vanderer", town="town01", weights_dir=wdir)
    assert cfg.vae.scale_factor == pytest.approx(man["nets"]["vae"]["scale_factor"])
    assert mans["policy"]["town"] == "town01"
    assert os.path.exists(os.path.join(wdir, "train_curves_vae_policy_world_model.png"))  # named by the nets trained
    # --init-from: the policy trains on from the unpacked one (its sha in the manifest), at half the rate
    out2, stdout2 = _device_run(tmp_path / "warm", "policy", ["--vae-from", wdir, "--init-from", wdir,
                                                              "--no-finetune", "--junction-repeat", "3"])
    man2 = json.load(open(os.path.join(out2, "manifest.json")))
    jr = man2["nets"]["policy"]["junction_repeat"]  # --junction-repeat: those windows drawn 3 times
    assert jr["repeat"] == 3 and man2["nets"]["policy"]["windows"] == jr["windows"] + 2 * jr["junction_windows"]
    want = json.load(open(os.path.join(wdir, "policy.json")))["sha256"]
    assert man2["nets"]["policy"]["init_from"]["sha256"] == want and man2["nets"]["policy"]["finetune"]
    assert man2["nets"]["policy"]["train_config"]["lr"] == pytest.approx(
        0.5 * tr.DEFAULTS["policy"].lr) and "policy: from" in stdout2
    # --finetune-only: the base stays the unpacked one, bit for bit; only the towns' fine-tunes train
    out3, stdout3 = _device_run(tmp_path / "ft", "policy", ["--vae-from", wdir, "--init-from", wdir,
                                                            "--finetune-only", "--finetune-towns", "town02",
                                                            "--recovery-length", "5", "--augment-junction", "6",
                                                            "--augment-junction-margin-m", "1000"])
    man3 = json.load(open(os.path.join(out3, "manifest.json")))
    # --augment-junction: perturbed windows in junction discs (the synthetic drives reach none: a wide
    # margin makes every window count), the town02 ones in its fine-tune
    aj = man3["augment"]["junction"]
    assert 0 < aj["windows"] <= 6 and aj["yaw_max_deg"] == 45.0 and "windows" not in man3["augment"]
    assert man3["nets"]["policy_town02"]["extra_windows"] > 0
    assert man3["nets"]["policy"]["steps"] == 0 and man3["nets"]["policy_town02"]["steps"] > 0
    assert "policy_town01" not in man3["nets"]  # --finetune-towns: the others are not fine-tuned
    shipped = tr.from_msgpack(open(os.path.join(out, "policy.msgpack"), "rb").read())["params"]
    kept = tr.from_msgpack(open(os.path.join(out3, "policy.msgpack"), "rb").read())["params"]
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(shipped),
                                                     jax.tree_util.tree_leaves(kept)))
    assert man3["nets"]["policy_town02"]["val_loss_base"] is not None and "policy_ft" in stdout3
    # --finetune-from-towns: a second round starts town02 from its own fine-tune, town01 from the base
    wdir2 = str(tmp_path / "weights2")
    shutil.copytree(wdir, wdir2)
    device_train.unpack(out3, str(tmp_path / "weights_ft"))
    for ext in ("msgpack", "json"):
        shutil.copy(os.path.join(tmp_path, "weights_ft", f"policy_town02.{ext}"), wdir2)
        os.remove(os.path.join(wdir2, f"policy_town01.{ext}"))  # no town01 fine-tune: it starts from the base
    out4, _ = _device_run(tmp_path / "ft2", "policy", ["--vae-from", wdir2, "--init-from", wdir2, "--finetune-only",
                                                       "--finetune-from-towns", "--finetune-towns", "town01,town02"])
    man4 = json.load(open(os.path.join(out4, "manifest.json")))
    t2, t1 = man4["nets"]["policy_town02"], man4["nets"]["policy_town01"]
    assert t2["init"] == "policy_town02.msgpack" and t1["init"] == "base" and "val_loss_start" not in t1
    assert t2["init_sha256"] == json.load(open(os.path.join(wdir2, "policy_town02.json")))["sha256"]
    assert t2["val_loss_start"] is not None and t2["val_loss_start"] != t2["val_loss_base"]
    # a --towns subset against a VAE of other towns fails before collecting, not after
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "device_train.py"), "--preset", "tiny", "--budget-s", "60",
           "--data", str(tmp_path / "sub_data"), "--out", str(tmp_path / "sub_out"), "--towns", "town01",
           "--stages", "collect,policy", "--vae-from", wdir]
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode != 0 and "trained on other towns than --towns town01" in p.stdout + p.stderr
    assert not os.path.exists(tmp_path / "sub_data" / "manifest.json")  # nothing collected
    for bad in (["--finetune-only"], ["--init-from", wdir, "--finetune-from-towns"], ["--finetune-towns", "town09"],
                ["--towns", "town01", "--finetune-towns", "town02"],
                ["--init-from", wdir, "--finetune-only", "--no-finetune"],
                ["--lateral-noise-fade", "10"], ["--lateral-noise", "0.3", "--lateral-noise-fade", "-1"],
                ["--lane-offset", "1.5"],
                ["--init-from", str(tmp_path / "none")], ["--junction-repeat", "0"],
                ["--augment-junction", "4"], ["--recovery-length", "5", "--augment-junction", "4",
                                              "--augment-junction-yaw-deg", "90"]):
        with pytest.raises(SystemExit):
            device_train.parse(["--out", str(tmp_path / "o"), *bad])


def test_exact_step_counts_with_partial_chunks(tmp_path):
    params, lf, sf, data = _regression_task()
    ck = str(tmp_path / "r.ckpt.msgpack")
    a = tr.fit("reg", params, lf, sf, data, TC, steps=12, ckpt_path=ck, progress=False)
    assert a.step == 12 and [h["step"] for h in a.history] == [5, 10, 12]
    b = tr.fit("reg", params, lf, sf, data, TC, steps=13, ckpt_path=ck, progress=False)
    assert b.step == 13 and b.steps_this_run == 1
    c = tr.fit("reg", params, lf, sf, data, TC, steps=13, ckpt_path=ck, progress=False)
    assert c.steps_this_run == 0


def test_train_cli_errors(tmp_path):
    from vanderer_jax import cli

    assert cli.main(["train", "policy", "--data", str(tmp_path / "none"), "--out", str(tmp_path / "w"),
                     "--steps", "1"]) == 2
    assert cli.main(["train", "policy", "--preset", "huge", "--data", str(tmp_path), "--out",
                     str(tmp_path / "w"), "--steps", "1"]) == 2
    d = str(tmp_path / "d")
    ds.write_synthetic(d, ["town01"], 2, 16, 32, all_towns=list(TOWN_NAMES))
    assert cli.main(["train", "policy", "--preset", "tiny", "--data", d, "--out", str(tmp_path / "w")]) == 2
    assert cli.main(["train", "vae", "--preset", "tiny", "--data", d, "--out", str(tmp_path / "w"),
                     "--steps", "1", "--town", "town01"]) == 2
    assert cli.main(["train", "vae", "--preset", "cpu", "--data", d, "--out", str(tmp_path / "w"),
                     "--steps", "1"]) == 2  # 32 px data, 128 px preset


def test_preflight_refuses_paper_outputs_unless_they_stay(tmp_path):
    """The paper preset's nets exceed what a device call returns (16 MiB a file): refused up
    front, before GPU time is spent, unless --outputs-stay says a later call on the same warm
    machine reads them (scripts/device_paper_tables.sh)."""
    sys.path.insert(0, os.path.join(ROOT, "scripts"))
    try:
        import device_train
    finally:
        sys.path.pop(0)
    from vanderer_jax.config import get_preset

    stages = ["policy", "world_model"]
    base = ["--out", str(tmp_path / "o"), "--preset", "paper", "--no-finetune"]
    with pytest.raises(ValueError, match="would not fit"):
        device_train.preflight_sizes(get_preset("paper"), stages, device_train.parse(base), 5)
    sizes = device_train.preflight_sizes(get_preset("paper"), stages, device_train.parse(base + ["--outputs-stay"]), 5)
    assert sizes["world_model.msgpack"] > 16 * 2 ** 20


def test_perturbed_views_are_rendered_at_their_poses():
    """augment renders each window's views at its own poses: the latents are the VAE's of
    `render_pose` frame by frame, and the features the context encoder's of those latents."""
    from vanderer_jax import policy
    from vanderer_jax.env import make_env, towns
    from vanderer_jax.nets import vae as vae_net
    from vanderer_jax.train import augment

    cfg, vcfg = TINY.policy, TINY.vae
    env = make_env(("town01", "town02"), TINY.env)
    vae = vae_net.init_vae(jax.random.PRNGKey(1), vcfg)
    pol = policy.init_policy(jax.random.PRNGKey(2), cfg, vcfg.latent_shape)
    c = cfg.context_frames
    p0 = [np.asarray(towns.get_town(t).start_poses(0)[0], np.float32) for t in ("town01", "town02")]
    poses = np.stack([np.stack([p + np.float32([k, 0.3 * k, 0.05 * k]) for k in range(c)]) for p in p0 + p0[:1]])
    town = np.array([0, 1, 0])
    lat = augment.perturbed_latents(env, vae, vcfg, cfg, town, poses, chunk=2)
    assert lat.shape == (3, c) + vcfg.latent_shape
    for w in (0, 1):
        frames = jnp.stack([env.render_pose(int(town[w]), jnp.asarray(q)) for q in poses[w]])
        np.testing.assert_allclose(lat[w], np.asarray(vae_net.vae_encode(vae, vcfg, frames)), rtol=1e-4, atol=1e-4)
    feat = augment.perturbed_features(env, vae, vcfg, pol, cfg, town, poses, chunk=2)
    np.testing.assert_allclose(feat, np.asarray(policy.encode_context(pol, cfg, jnp.asarray(lat))), rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="context_poses"):
        augment.perturbed_latents(env, vae, vcfg, cfg, town, poses[:, :2])
