"""experiments/eval_policy.py and experiments/eval_world_model.py end to end on the tiny preset
with random nets (a synthetic held-out data folder stands in for collected expert drives, so no
MJX drive has to compile); the study script's own smoke test is in test_curiosity_cost.py."""

import io
import json
import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "experiments"))

import eval_policy  # noqa: E402
import eval_world_model  # noqa: E402
import label_drift  # noqa: E402
from vanderer_jax.config import COSTS  # noqa: E402


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    from vanderer_jax.data import dataset as ds

    d = str(tmp_path_factory.mktemp("heldout"))
    ds.write_synthetic(d, ["town02"], drives_per_town=2, steps=22, image_size=32)  # 1 train + 1 val drive
    return d


def _finite(x):
    return x is not None and np.isfinite(x)


def test_eval_policy_end_to_end(tmp_path, data_dir):
    # ours only: NoMaD's EfficientNet takes ~10 s more to initialise and compile on a loaded 2-core
    # CPU; its path is covered by test_nomad_min_over_samples_error below
    res = eval_policy.main(["--preset", "tiny", "--random-init", "--towns", "town02", "--data", data_dir,
                            "--max-windows", "4", "--max-frames", "8", "--recon-examples", "2",
                            "--pf-calls-per-start", "0", "--methods", "ours", "--out-dir", str(tmp_path),
                            "--img-dir", str(tmp_path), "--quiet"])
    for k in ("markdown", "json", "recon_png"):
        assert os.path.getsize(res["paths"][k]) > 0 and res["paths"][k].startswith(str(tmp_path))
    saved = json.load(open(res["paths"]["json"]))
    assert _finite(saved["vae"]["all"]["mean"]) and saved["vae"]["all"]["n"] == 8
    e = saved["policy"]["town02"]["ours"]["min_fde"]
    assert e["n"] == 4 and _finite(e["mean"]) and e["mean"] >= 0
    assert e["mean"] <= saved["policy"]["town02"]["ours"]["mean_fde"]["mean"] + 1e-6  # min <= mean over samples
    assert _finite(saved["policy"]["town02"]["ours"]["lateral_bias_m"]["mean"])
    assert "nomad" not in saved["policy"]["town02"]


def test_nomad_min_over_samples_error(data_dir):
    import jax

    from vanderer_jax.data import dataset as ds

    cfg = eval_policy.ccs.build_config("tiny")
    nets, cfg, info = eval_policy.ccs.load_nets(cfg, ["nomad"], random_init=True)
    assert info == {"nomad": "random-init"}
    data, _ = eval_policy.heldout_data(cfg, ["town02"], data_dir, "val")
    widx = ds.window_index(data.drive, data.step, cfg.nomad.context_frames, cfg.nomad.horizon)[:3]
    ctx = data.frames[widx[:, None] + np.arange(-(cfg.nomad.context_frames - 1), 1)]
    wp = eval_policy.sample_waypoints("nomad", nets["nomad"], cfg.nomad, ctx, jax.random.key(0), samples=5)
    assert wp.shape == (3, 5, cfg.nomad.horizon, 2) and np.all(np.isfinite(wp))
    target = eval_policy.window_targets(data.poses, widx, cfg.nomad.horizon)
    e = eval_policy.final_errors(wp, target)
    np.testing.assert_allclose(e["min"], np.linalg.norm(wp[:, :, -1] - target[:, None, -1], axis=-1).min(1))
    assert np.all(e["min"] <= e["mean"] + 1e-6)


def test_lateral_bias_is_the_signed_sideways_miss_in_the_robot_frame():
    """Plans 0.4 m left of the expert's (the robot frame's +y) read +0.4; the sideways miss is the
    best sample's, so a sample on another exit (far right) does not pull it."""
    target = np.zeros((2, 8, 2))
    target[..., 0] = np.arange(1, 9)  # straight ahead
    pred = np.repeat(target[:, None], 3, 1).copy()
    pred[0, :, :, 1] += 0.4
    pred[1, :, :, 1] += np.array([-0.3, -6.0, 0.8])[:, None]  # best: 0.3 m right; one sample turns right
    e = eval_policy.final_errors(pred, target)
    np.testing.assert_allclose(e["lateral"], [0.4, -0.3], atol=1e-12)
    np.testing.assert_allclose(e["min"], [0.4, 0.3], atol=1e-12)
    left = eval_policy.final_errors(-pred, -target)  # the same plans seen backwards: the signs flip
    np.testing.assert_allclose(left["lateral"], [-0.4, 0.3], atol=1e-12)


def test_heldout_expert_options_are_for_collected_drives_only(data_dir):
    """The expert's junction arcs and line shape collected drives; a data folder has its own."""
    cfg = eval_policy.ccs.build_config("tiny")
    with pytest.raises(ValueError, match="arc_tangent_scale"):
        eval_policy.heldout_data(cfg, ["town02"], data_dir, "val", arc_tangent_scale=1.5)
    with pytest.raises(ValueError, match="lane_offset_m"):
        eval_policy.heldout_data(cfg, ["town02"], data_dir, "val", lane_offset_m=0.4)
    # refused by the CLI before anything is collected or loaded
    for bad in (["--arc-tangent-scale", "0"], ["--lane-offset", "1.5"]):
        with pytest.raises(SystemExit):
            eval_policy.main(["--preset", "tiny", *bad])


def test_label_drift_places_plans_in_the_world():
    # a drive's own next poses, put in the robot frame of its current pose, come back where they were
    t = np.linspace(0, 3, 9)
    path = np.stack([10 + 20 * np.sin(t), -5 + 15 * (1 - np.cos(t))], 1)  # a curve, heading varies
    yaw = np.arctan2(np.gradient(path[:, 1]), np.gradient(path[:, 0]))
    poses = np.concatenate([path, yaw[:, None]], 1)[None]
    c, s = np.cos(poses[0, 0, 2]), np.sin(poses[0, 0, 2])
    d = poses[0, 1:, :2] - poses[0, 0, :2]
    robot = np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], 1)[None]
    world = label_drift.plan_world_poses(poses[:, 0], robot)
    np.testing.assert_allclose(world[..., :2], poses[..., :2], atol=1e-9)
    assert world[0, 0, 2] == poses[0, 0, 2]
    step = np.diff(poses[0, :, :2], axis=0)
    np.testing.assert_allclose(world[0, 1:, 2], np.arctan2(step[:, 1], step[:, 0]), atol=1e-9)
    # a plan 1 m to the left (y) of a car heading north lies 1 m west of it
    north = np.array([[0.0, 0.0, np.pi / 2]])
    w = label_drift.plan_world_poses(north, np.array([[[0.0, 1.0]]]))
    np.testing.assert_allclose(w[0, 1, :2], [-1.0, 0.0], atol=1e-12)


def test_collision_rates_pool_runs():
    runs = [{"method": "random", "town": "town02", "metrics": {"collisions": c, "policy_calls": 100.0,
                                                                "area_m2": 160.0, "apl_m": 2.0}} for c in (1, 2, 3)]
    runs.append({"method": "nomad", "town": "town02", "metrics": {"collisions": 0.0, "policy_calls": 50.0,
                                                                   "area_m2": 32.0, "apl_m": 1.0}})
    r = eval_policy.collision_rates(runs)
    assert r["random"]["town02"]["pf_percent"] == pytest.approx(2.0)  # 6 onsets / 300 calls
    assert r["random"]["town02"]["runs"] == 3 and r["random"]["town02"]["area_m2_mean"] == 160.0
    assert r["nomad"]["town02"]["pf_percent"] == 0.0


def test_eval_world_model_end_to_end(tmp_path, data_dir):
    res = eval_world_model.main(["--preset", "tiny", "--random-init", "--towns", "town02", "--data", data_dir,
                                 "--max-windows", "4", "--rank-states", "2", "--grid-examples", "2",
                                 "--out-dir", str(tmp_path), "--img-dir", str(tmp_path), "--quiet"])
    for k in ("markdown", "json", "figure"):
        assert os.path.getsize(res["paths"][k]) > 0 and res["paths"][k].startswith(str(tmp_path))
    saved = json.load(open(res["paths"]["json"]))
    pooled = saved["prediction"]["pooled"]
    assert sorted(pooled, key=int) == ["1", "4", "8"]
    for k in pooled.values():
        for b in eval_world_model.BASELINES:
            assert _finite(k[b]["mse"]["mean"]) and _finite(k[b]["paper"]["mean"])
    assert saved["ranking"]["states"] == 2
    for c in COSTS:
        assert len(saved["ranking"]["raw"][c]["rho"]) == 2


def test_drive_database_and_top_quarter():
    lat = np.arange(10, dtype=np.float32)[:, None, None, None] * np.ones((1, 2, 2, 1), np.float32)
    step = np.array([0, 1, 2, 3, 4, 0, 1, 2, 3, 4])  # two drives of 5 frames
    db, valid = eval_world_model.drive_database(lat, step, 8, db_stride=2, capacity=4)
    assert valid.tolist() == [True, True, False, False]  # frames 6 and 8 of the second drive only
    assert db[:2, 0, 0, 0].tolist() == [6.0, 8.0]
    assert eval_world_model.top_quarter_hit([0.1, 0.9, 0.2, 0.3], [0.0, 1.0, 0.5, 0.2]) == 1.0
    assert eval_world_model.top_quarter_hit([0.9, 0.1, 0.2, 0.3], [0.0, 1.0, 0.5, 0.2]) == 0.0


def test_table1_paired_table_against_numpy():
    """Paired differences use the SAME (town, seed) of the reference row; unpaired runs are skipped."""
    import table1
    from vanderer_jax.sweep import RunSpec

    rng = np.random.default_rng(0)
    towns = ("town01", "town02")
    res, ref_area, van_area, ref_apl, van_apl = [], {}, {}, {}, {}
    for t in towns:
        for seed in range(3):
            ref_area[(t, seed)] = float(rng.uniform(1000, 2000))
            van_area[(t, seed)] = float(rng.uniform(1000, 2000))
            ref_apl[(t, seed)], van_apl[(t, seed)] = float(rng.uniform(2, 4)), float(rng.uniform(2, 4))
            for m, area, apl in (("random", ref_area, ref_apl), ("vanderer", van_area, van_apl)):
                res.append({"run_id": RunSpec(m, t, seed, None).run_id, "seed": seed,
                            "metrics": {"area_m2": area[(t, seed)], "apl_m": apl[(t, seed)]}})
    # an extra vanderer run with no reference partner must be left out
    res.append({"run_id": RunSpec("vanderer", "town01", 7, None).run_id, "seed": 7,
                "metrics": {"area_m2": 5000.0, "apl_m": 9.0}})
    out = table1.paired_table(res, [("random", None), ("vanderer", None), ("rnd", None)], towns)
    def cells_of(town):
        row = next(line for line in out.splitlines() if line.startswith(f"| VANDERER | {town} |"))
        return [c.strip() for c in row.strip("|").split("|")][1:]

    for town, keys in (("**pooled**", list(ref_area)), ("town02", [k for k in ref_area if k[0] == "town02"])):
        d = np.array([van_area[k] - ref_area[k] for k in keys])
        a = np.array([van_apl[k] - ref_apl[k] for k in keys])
        cells, n = cells_of(town), len(keys)
        assert cells[1] == str(n)
        assert cells[2] == f"{d.mean():+.0f}"
        assert cells[3] == f"{d.std(ddof=1) / np.sqrt(n):.0f}"
        assert cells[4] == f"{100 * d.mean() / np.mean([ref_area[k] for k in keys]):+.1f} %"
        assert cells[5] == f"{int((d > 0).sum())}/{n}"
        assert cells[6] == f"{a.mean():+.2f}" and cells[7] == f"{a.std(ddof=1) / np.sqrt(n):.2f}"
    assert "| DP-RND | town01 | 0 | not run |" in out
    assert "| NoMaD* |" not in out  # the reference row itself is not listed


def test_result_file_tag_and_shrink_png(tmp_path):
    """--tag suffixes the output name; shrink_png keeps the figure's size and, for a plot's few
    colours, its pixels, while making the file smaller."""
    import _common
    import cv2

    args = _common.parser("t").parse_args(["--preset", "tiny", "--tag", "_300"])
    assert _common.result_file(args, "table1", "md").endswith(os.path.join("results", "table1_tiny_300.md"))
    assert _common.result_file(_common.parser("t").parse_args([]), "fig", "png").endswith("fig_cpu.png")

    img = np.full((120, 200, 3), 255, np.uint8)  # white, with three coloured bars and noise-free text
    for i, c in enumerate(((31, 119, 180), (255, 127, 14), (44, 160, 44))):
        img[20:100, 20 + 60 * i:60 + 60 * i] = c
    cv2.putText(img, "area", (5, 115), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    path = str(tmp_path / "fig.png")
    cv2.imwrite(path, img[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 0])
    before = os.path.getsize(path)
    _common.shrink_png(path)
    out = cv2.imread(path)[..., ::-1]
    assert out.shape == img.shape and os.path.getsize(path) < before
    assert np.abs(out.astype(int) - img.astype(int)).max() <= 8  # palette error on antialiased text only
    assert (out[20:100, 20:60] == (31, 119, 180)).all()


def test_runs_archive_round_trip_fills_only_missing_runs(tmp_path):
    """The shipped runs are an xz archive beside their folder: pack -> unpack restores a fresh
    clone's folder byte for byte, never overwrites a run already there, and ignores members
    outside the folder; runs_dir unpacks on its own."""
    import argparse
    import tarfile

    import _common

    folder = tmp_path / "runs_x"
    folder.mkdir()
    runs = {f"m_town0{i}_s0.json": json.dumps({"i": i, "area_m2": 100.0 * i}) for i in range(1, 4)}
    for name, text in runs.items():
        (folder / name).write_text(text)
    (folder / "notes.txt").write_text("not a run")
    archive = _common.pack_runs(str(folder))
    assert archive == str(folder) + ".txz"
    first = open(archive, "rb").read()
    assert _common.pack_runs(str(folder)) == archive and open(archive, "rb").read() == first  # deterministic
    with tarfile.open(archive, "r:xz") as tar:
        assert sorted(tar.getnames()) == sorted(f"runs_x/{n}" for n in runs)

    # a fresh clone: no folder -> every run comes back, identical
    import shutil
    shutil.rmtree(folder)
    args = argparse.Namespace(runs=str(folder), preset="cpu")
    assert _common.runs_dir(args) == str(folder)
    assert {p.name: p.read_text() for p in folder.iterdir()} == runs
    assert not list(folder.glob("*.tmp"))

    # a rerun's newer result stays; a deleted one returns; nothing to do -> 0
    (folder / "m_town01_s0.json").write_text("newer")
    (folder / "m_town02_s0.json").unlink()
    assert _common.unpack_runs(str(folder)) == 1
    assert (folder / "m_town01_s0.json").read_text() == "newer"
    assert (folder / "m_town02_s0.json").read_text() == runs["m_town02_s0.json"]
    assert _common.unpack_runs(str(folder)) == 0

    # members outside <folder name>/ are skipped
    import io
    with tarfile.open(archive, "w:xz") as tar:
        for name in ("other/evil.json", "runs_x/../evil.json", "runs_x/ok.json"):
            info = tarfile.TarInfo(name)
            info.size = 2
            tar.addfile(info, io.BytesIO(b"{}"))
    assert _common.unpack_runs(str(folder)) == 1
    assert (folder / "ok.json").exists() and not (tmp_path / "evil.json").exists()
    assert not (tmp_path / "other").exists()
    assert _common.unpack_runs(str(tmp_path / "no_archive")) == 0


def test_shipped_run_archives_hold_whole_runs():
    """Every shipped archive unpacks to run JSONs that the sweep's reader understands (and, where
    it ships them, decisions.npz files that numpy reads). Each archive is read as a stream up to
    its first 10 runs and 3 decision files: xz has no index, so listing a whole archive means
    decompressing all of it (about a minute over the shipped ones)."""
    import tarfile

    import _common

    results = os.path.join(os.path.dirname(_common.__file__), "results")
    archives = [f for f in os.listdir(results) if f.startswith("runs_") and f.endswith(".txz")]
    assert "runs_cpu.txz" in archives and "runs_cpu_300.txz" in archives
    for a in archives:
        runs = decisions = 0
        with tarfile.open(os.path.join(results, a), "r|xz") as tar:
            for m in tar:
                if m.isfile() and m.name.endswith(".decisions.npz") and decisions < 3:
                    with np.load(io.BytesIO(tar.extractfile(m).read())) as d:
                        assert {"cand_end", "scores", "executed", "poses"} <= set(d.files), (a, m.name)
                    decisions += 1
                elif m.isfile() and m.name.endswith(".json") and runs < 10:
                    run = json.loads(tar.extractfile(m).read())
                    assert {"method", "town", "seed", "metrics", "config"} <= set(run), (a, m.name)
                    assert run["metrics"]["area_m2"] >= 0
                    runs += 1
                if runs == 10 and decisions == 3:
                    break
        assert runs, f"{a} holds no run"  # a sweep in progress ships the runs it has


def test_contact_spans_and_slip():
    import collisions as C

    # 2 calls x 4 steps: a contact begins at step 1, leaves at 3, a second begins at 5 and holds
    onsets = np.array([[0, 1, 0, 0], [0, 1, 0, 0]], bool)
    contact = np.array([[0, 1, 1, 0], [0, 1, 1, 1]], bool)
    spans = C.contact_spans(onsets, contact)
    assert [a for a, _ in spans] == [1, 5]
    assert [h.tolist() for _, h in spans] == [[1, 2], [5, 6, 7]]
    # a body yawed 30 degrees right of its motion along +x slips +30; standing still counts 0
    poses = np.array([[0, 0, -np.pi / 6], [1, 0, -np.pi / 6], [1, 0, -np.pi / 6]])
    np.testing.assert_allclose(C.slip_deg(poses), [0.0, 30.0, 0.0], atol=1e-9)


def test_plan_shift_moves_every_executed_plan_to_the_cars_left():
    """`collisions.drive_fn(..., plan_shift_m)`: the first call's plan (same state, same key) is
    the unshifted one moved +0.4 m in the robot frame's y (the car's left), and the env tracks it
    (another path); one compile serves every shift."""
    import collisions as C
    import jax

    from vanderer_jax import pretrained
    from vanderer_jax.config import get_preset
    from vanderer_jax.env import make_env
    from vanderer_jax.sweep import seed_keys

    cfg = get_preset("tiny").replace(guidance={"strategy": "random"}, env={"town": "town01"})
    params = pretrained.random_params(cfg, jax.random.key(0), "random")
    env = make_env("town01", cfg.env)
    rk, pk = seed_keys(0)
    drive = C.drive_fn(cfg, env, 1)
    recs = [jax.device_get(drive(params, rk[None], pk[None], shift)[1]) for shift in (0.0, 0.4)]
    (pose0, wp0, sub0, _, _), (pose1, wp1, sub1, _, _) = recs
    np.testing.assert_allclose(pose1[0, 0], pose0[0, 0])
    np.testing.assert_allclose(wp1[0, 0, :, 0], wp0[0, 0, :, 0], atol=1e-6)
    np.testing.assert_allclose(wp1[0, 0, :, 1] - wp0[0, 0, :, 1], 0.4, atol=1e-5)
    assert not np.allclose(sub1, sub0)  # the env drove the moved plan


def test_hit_side():
    import collisions as C

    # a long box along x, 2 m above a car heading +x, is on its left; heading -x, on its right;
    # a box yawed 90 degrees whose long side reaches over the car's path ahead is judged at its
    # nearest point, which lies right of a car heading +y
    box = np.array([0.0, 2.0, 0.0, 10.0, 0.5, 0.5, 0.0])
    assert C.hit_side(np.array([3.0, 0.0, 0.0]), box) == "left"
    assert C.hit_side(np.array([3.0, 0.0, np.pi]), box) == "right"
    yawed = np.array([3.0, 0.0, 0.0, 10.0, 0.5, 0.5, np.pi / 2])  # spans x in [2.5, 3.5]
    assert C.hit_side(np.array([0.0, 0.0, np.pi / 2]), yawed) == "right"
    assert C.hit_side(np.array([0.0, 0.0, -np.pi / 2]), yawed) == "left"


def test_turn_clearance_splits_the_gap_by_side():
    """`side_gaps`: a car driving +x with a curb box 1 m right of its footprint and another 3 m
    left of it gets 1 m on the right and 3 m on the left; `side_cell` reads a right turn's inner
    side as the right."""
    import turn_clearance as TC
    from collisions import box_gaps_fn

    half = np.array([2.1, 0.9], np.float32)
    poses = np.stack([np.linspace(0, 10, 21), np.zeros(21), np.zeros(21)], -1).astype(np.float32)
    boxes = np.array([[5.0, -2.4, 0, 20.0, 0.5, 0.5, 0.0], [5.0, 4.4, 0, 20.0, 0.5, 0.5, 0.0]], np.float32)
    g = TC.side_gaps(box_gaps_fn(), poses, half, boxes)
    assert abs(g["right"] - 1.0) < 1e-3 and abs(g["left"] - 3.0) < 1e-3
    rows = [{"class": "right", "plan_gap_left": 3.0, "plan_gap_right": 1.0}]
    assert TC.side_cell(rows, "plan") == "1.00 / 3.00"
    # the clean routes' plans are junction_exits' own; a lane offset moves the route left by it
    import _junctions as J
    import junction_exits as JE

    st = J.approach_states("town01", 1, 0)[0]
    route = TC.offset_route(st, 0, 1.5, 0.0)
    np.testing.assert_allclose(JE.route_plan(np.asarray(st.pose, np.float64), route),
                               JE.expert_route_plans(st, arc_tangent_scale=1.5)[0], atol=1e-6)
    left = TC.offset_route(st, 0, 1.5, 0.4)
    yaw = float(st.pose[2])
    np.testing.assert_allclose(left[:20] - route[:20], np.tile(0.4 * np.array([-np.sin(yaw), np.cos(yaw)]), (20, 1)),
                               atol=0.02)  # the first metres run along the approach lane


def test_curb_recovery_geometry():
    import curb_recovery as CR

    # a lane along +x through (10, 5): the car 0.5 m right of it, its body 10 degrees right
    pt = np.array([10.0, 5.0, 1.0, 0.0])
    poses = CR.state_poses(pt, 0.5, 10.0)
    np.testing.assert_allclose(poses[-1], [10.0, 4.5, -np.radians(10.0)], atol=1e-6)
    np.testing.assert_allclose(poses[:, 0], [10 - 13.5, 10 - 9.0, 10 - 4.5, 10.0], atol=1e-5)
    assert np.allclose(poses[:, 1], 4.5) and np.allclose(poses[:, 2], poses[-1, 2])
    # a plan straight along that body runs further right: 5 m ahead, +5 sin(10 deg)
    off = CR.plan_offsets(poses[-1].astype(np.float64), pt, np.array([[5.0, 0.0], [10.0, 0.0]]))
    np.testing.assert_allclose(off, 0.5 + np.array([5.0, 10.0]) * np.sin(np.radians(10.0)), atol=1e-5)
    # the curb placement touches the curb: in contact a hair to the right, clear a hair to the left
    w = 3.5
    o = CR.curb_offset(w, 20.0)
    assert CR.into_curb(np.array([o + 1e-3]), np.array([20.0]), w)[0]
    assert not CR.into_curb(np.array([o - 1e-3]), np.array([20.0]), w)[0]


def test_plan_clips_and_clean_expert_routes():
    """A plan that drives through a curb box clips, one beside it does not; the clean expert
    route through every exit of real junction approaches stays off the curbs, and the data's
    noisy routes clip more often than the same routes faded at the nodes."""
    import _junctions as J
    import junction_exits as JE
    from collisions import box_gaps_fn
    from vanderer_jax.data.expert import ExpertConfig

    gaps, half = box_gaps_fn(), np.array([2.1, 0.9], np.float32)
    box = np.array([[10.0, 0.0, 0.0, 1.0, 1.0, 0.5, 0.0]], np.float32)  # x, y, z, half sizes, yaw
    pose = np.array([0.0, 0.0, 0.0])
    through = np.array([[[5.0, 0.0], [12.0, 0.0]]])
    beside = np.array([[[5.0, 4.0], [12.0, 4.0]]])
    assert JE.plan_clips(pose, through, box, gaps, half).tolist() == [True]
    assert JE.plan_clips(pose, beside, box, gaps, half).tolist() == [False]
    states = J.approach_states("town01", 6, 0)
    boxes = JE.curb_boxes("town01")
    rng = np.random.default_rng(0)
    clean, noisy, faded = [], [], []
    for st in states:
        plans = JE.expert_route_plans(st)
        assert plans.shape == (len(st.exit_nodes), 8, 2)
        assert np.all(np.diff(plans[:, :, 0], axis=1)[:, :2] > 3.0)  # forward, ~5 m apart, at first
        clean.append(JE.plan_clips(st.pose, plans, boxes, gaps, half).mean())
        for out, fade in ((noisy, 0.0), (faded, 10.0)):
            p = JE.expert_route_plans(st, ecfg=ExpertConfig(lateral_noise_m=0.6, lateral_noise_fade_m=fade), rng=rng,
                                      draws=8)
            out.append(JE.plan_clips(st.pose, p, boxes, gaps, half).mean())
    assert max(clean) == 0.0
    assert np.mean(noisy) > np.mean(faded) + 0.05


def test_route_exits_names_the_exit_of_a_plan_that_ends_mid_turn():
    """`route_exits`: a point on exit e's route inside the junction disc, past where the routes
    part, is exit e (the disc rule, `classify_exit`, leaves it unclassified); a point on the
    shared approach and one far from every route are unclassified."""
    import _junctions as J
    import junction_exits as JE

    named = 0
    for st in J.approach_states("town05", 8, 0):
        routes = [JE.exit_route(st, e) for e in range(len(st.exit_nodes))]
        assert JE.route_exits(st, st.pose[None, :2], routes).tolist() == [-1]  # the car: on every route
        far = st.node_xy + 4 * JE.ROUTE_TOL_M + st.node_radius * np.array([1.0, 1.0])
        assert JE.route_exits(st, far[None], routes).tolist() == [-1]
        for e, r in enumerate(routes):
            inside = r[np.linalg.norm(r - st.node_xy, axis=1) < st.node_radius - 1.0]
            apart = [p for p in inside if min(np.linalg.norm(q - p, axis=1).min()
                                               for k, q in enumerate(routes) if k != e) > 2 * JE.ROUTE_MARGIN_M]
            if apart:
                p = apart[-1]
                assert J.classify_exit(st, p) == -1
                assert JE.route_exits(st, p[None], routes).tolist() == [e]
                named += 1
    assert named >= 8


def test_turn_clips_states_lie_on_the_expert_route_and_the_clip_test_sees_a_plan_into_the_curb():
    """`turn_clips.turn_states`: the car and its context poses lie on the lane-centre route 4.5 m
    apart, the expert's label there clears every curb over its whole 8 waypoints, and the same
    label pushed 8 m to the right clips a curb within its executed part on the approach."""
    import _junctions as J
    import junction_exits as JE
    import turn_clips as TC
    from collisions import box_gaps_fn
    from vanderer_jax.env.mjcf import CAR_HALF

    car_half = np.asarray(CAR_HALF[:2], np.float32)
    gaps_fn = box_gaps_fn()
    states = TC.turn_states("town01", 12, 0, 15.0, 10.0)
    assert len(states) == 12 and {s["where"] for s in states} >= {"before", "in"}
    boxes = JE.curb_boxes("town01")
    pushed = []
    for s in states:
        poses = s["poses"]
        steps = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
        assert np.all(steps > 3.0) and np.all(steps <= J.CALL_SPACING_M + 1e-3)  # chords of a 4.5 m arc
        assert -15.0 - 1e-3 <= s["to_node_m"] <= 10.0 + 1e-3
        pose = poses[-1]
        assert not JE.plan_clips(pose, s["label"][None], boxes, gaps_fn, car_half)[0]
        if s["where"] == "before":
            off = s["label"] - np.array([0.0, 8.0])
            pushed.append(JE.plan_clips(pose, off[None], boxes, gaps_fn, car_half, 2)[0])
    assert pushed and np.mean(pushed) >= 0.8


def test_turn_clips_perturbed_states_leave_the_route_by_the_drawn_turn_and_shift_clear_of_boxes():
    """`turn_states(..., perturb_yaw_deg, perturb_offset_m)`: every car and its context poses are
    the unperturbed ones turned by the state's psi and shifted by its d along their right normals
    (|psi|, |d| within the bounds), none on a box, and the car sits |d| beside the route (its
    2nd label waypoint, on the route, comes back by that much)."""
    import turn_clips as TC
    from vanderer_jax.data.recovery import cars_collide
    from vanderer_jax.env import towns

    town = towns.get_town("town01")
    got = TC.turn_states("town01", 10, 0, 15.0, 10.0, None, 30.0, 1.0)
    assert len(got) >= 8
    assert max(abs(s["psi_deg"]) for s in got) > 5.0 and max(abs(s["shift_m"]) for s in got) > 0.2
    rng = np.random.default_rng(3)
    for s in got:
        assert abs(s["psi_deg"]) <= 30.0 and abs(s["shift_m"]) <= 1.0
        assert not cars_collide(town, s["poses"], 0.1).any()
        car = s["poses"][-1].astype(np.float64)
        assert abs(abs(TC.route_offset(s["route"], car[None, :2])[0]) - abs(s["shift_m"])) < 0.05
        wp2 = s["label"][1]
        c, sn = np.cos(car[2]), np.sin(car[2])
        world = car[:2] + np.array([c * wp2[0] - sn * wp2[1], sn * wp2[0] + c * wp2[1]])
        assert abs(TC.route_offset(s["route"], world[None])[0]) < 0.05
        assert any(r.shape == s["route"].shape and np.array_equal(r, s["route"]) for r in s["routes"])
        assert TC.nearest_route_m(s["routes"], car[None, :2])[0] <= abs(s["shift_m"]) + 0.05
    # the perturbation itself: a straight route, poses turned and shifted exactly as drawn
    line = np.array([[0.0, 0.0, 0.0], [4.5, 0.0, 0.0], [9.0, 0.0, 0.0], [13.5, 0.0, 0.0]], np.float32)
    far = towns.get_town("town01")
    lane = max(far.lane_polylines, key=lambda p: np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    mid = np.asarray(lane[len(lane) // 2])
    q, psi, d = TC.perturb(far, line + np.r_[mid, 0.0].astype(np.float32), rng, 20.0, 0.5)
    np.testing.assert_allclose(q[:, 1] - mid[1], -d, atol=1e-4)  # right normal of heading +x is -y
    np.testing.assert_allclose(q[:, 2], -np.radians(psi), atol=1e-5)


def test_turn_clips_route_offset_is_the_signed_distance_beside_the_route_whatever_the_spacing():
    """`turn_clips.route_offset` against hand values: beside a straight route, and beside a
    quarter circle of radius 10 (left turn) a point on a radius 9 circle is 1 m inside (+, left),
    one on radius 11 is 1 m outside, at any angle along it."""
    import turn_clips as TC

    line = np.stack([np.arange(0, 20.5, 0.5), np.zeros(41)], 1)
    got = TC.route_offset(line, np.array([[3.2, 1.0], [10.0, -2.0], [19.9, 0.0]]))
    np.testing.assert_allclose(got, [1.0, -2.0, 0.0], atol=1e-9)
    a = np.linspace(0, np.pi / 2, 80)
    arc = np.stack([10 * np.sin(a), 10 - 10 * np.cos(a)], 1)  # from the origin heading +x, turning left
    b = np.array([0.3, 0.7, 1.2])
    inner = np.stack([9 * np.sin(b), 10 - 9 * np.cos(b)], 1)
    outer = np.stack([11 * np.sin(b), 10 - 11 * np.cos(b)], 1)
    np.testing.assert_allclose(TC.route_offset(arc, inner), 1.0, atol=0.02)
    np.testing.assert_allclose(TC.route_offset(arc, outer), -1.0, atol=0.02)


def test_trap_probe_takes_every_lane_end_and_flags_a_car_that_stops(tmp_path):
    """`trap_probe.probe_lanes` holds the lanes into town03's node-0 hairpin (one way on), which
    the junction approaches (>= 2 exits) leave out; `moved_last` is the distance over the last
    calls, so a car pressed into a curb (the same pose for the last calls) is trapped and one
    cruising 5 m per call is not; the script runs end to end (tiny untrained nets) and writes one
    row per lane and key."""
    import _junctions as J
    import trap_probe as TP
    from vanderer_jax.env import towns

    town = towns.get_town("town03")
    lanes = TP.probe_lanes(town)
    into_0 = [i for i in lanes if int(town.lane_edge[i][1]) == 0]
    assert into_0 and not set(into_0) & set(J.qualifying_lanes(town))
    assert set(J.qualifying_lanes(town)) <= set(lanes)
    cruise = np.stack([np.arange(10) * 5.0, np.zeros(10), np.zeros(10)], 1)
    stuck = cruise.copy()
    stuck[5:] = stuck[5]  # the last 4 calls end where the 6th did
    got = TP.moved_last(np.stack([cruise, stuck]), 4)
    np.testing.assert_allclose(got, [20.0, 0.0])
    rows = TP.main(["--preset", "tiny", "--random-init", "--towns", "town02", "--calls", "2", "--repeats", "2",
                    "--window", "1", "--out", str(tmp_path / "tp")])
    assert len(rows) == 2 * len(TP.probe_lanes(towns.get_town("town02")))
    assert {"trapped", "moved_last_m", "trapped_node"} <= set(rows[0])
    with pytest.raises(SystemExit):
        TP.main(["--window", "16", "--calls", "16"])


def test_trap_probe_drives_with_the_loaded_config_and_can_probe_one_node_guided(tmp_path, monkeypatch):
    """The drive is built with the config `load_params` returns (it carries the trained VAE's
    latent scale factor; the preset's default would feed the policy mis-scaled latents), and
    `--method vanderer --nodes 0` drives guided into town03's hairpin only."""
    import jax

    import junction_exits as JE
    import trap_probe as TP
    from vanderer_jax import pretrained
    from vanderer_jax.env import towns

    seen = []

    def fake_load(cfg, strategy, town=None, weights_dir=None, require_hash=True):
        cfg = cfg.replace(vae={"scale_factor": 1.75})
        return pretrained.random_params(cfg, jax.random.key(0), strategy), cfg, {}

    build = JE.build_drive

    def spy(cfg_by, env, calls):
        seen.extend((name, c.vae.scale_factor, c.guidance.strategy) for name, c in cfg_by.items())
        return build(cfg_by, env, calls)

    monkeypatch.setattr(pretrained, "load_params", fake_load)
    monkeypatch.setattr(JE, "build_drive", spy)
    rows = TP.main(["--preset", "tiny", "--towns", "town03", "--method", "vanderer", "--nodes", "0",
                    "--calls", "2", "--repeats", "1", "--window", "1", "--out", str(tmp_path / "tp")])
    assert seen == [("vanderer", 1.75, "vanderer")]
    town = towns.get_town("town03")
    into_0 = [i for i in TP.probe_lanes(town) if int(town.lane_edge[i][1]) == 0]
    assert [r["lane"] for r in rows] == into_0 and {r["node"] for r in rows} == {0}
    with pytest.raises(SystemExit):
        TP.main(["--nodes", "a,b"])


def test_executed_vs_candidates_measures_the_executed_plans_distance_to_the_scored_ones(tmp_path):
    """experiments/executed_vs_candidates.py: per guided, fully scored call, the distance from the
    executed plan's end to the nearest candidate end; unguided or unscored calls are left out."""
    import executed_vs_candidates as EVC

    n = 4
    cand_end = np.zeros((3, n, 2), np.float16)
    cand_end[:, :, 0] = np.arange(n) * 10.0  # ends at x = 0, 10, 20, 30
    executed = np.zeros((3, 8, 2), np.float16)
    executed[0, -1] = (12.0, 0.0)   # 2 m from the candidate at x = 10
    executed[1, -1] = (0.0, 7.0)    # 7 m from the one at x = 0
    executed[2, -1] = (55.0, 0.0)   # unguided: left out
    scores = np.ones((3, n), np.float32)
    dec = {"cand_end": cand_end, "executed": executed, "scores": scores, "guided": np.array([True, True, False])}
    np.testing.assert_allclose(EVC.executed_offsets(dec), [2.0, 7.0])
    partly = scores.copy()
    partly[1, 0] = -np.inf  # a call whose candidates were not all scored is left out too
    np.testing.assert_allclose(EVC.executed_offsets(dict(dec, scores=partly)), [2.0])
    np.savez(tmp_path / "vanderer_town01_s0.decisions.npz", **dec)
    row = [line for line in EVC.table(str(tmp_path), ["town01", "town02"]).splitlines() if line.startswith("| town")]
    assert row == ["| town | runs | guided calls | median (m) | share > 5 m | share > 10 m |",
                   "| town01 | 1 | 2 | 4.50 | 0.500 | 0.000 |"]


def test_hairpin_funnel_flags_a_run_that_ends_in_the_funnel_not_one_that_passes(tmp_path):
    """experiments/hairpin_funnel.py: the funnel is the ground past town03's node 0, not the
    hairpin route; a run whose car ends there, not moving, is a stall, one that passes through
    and drives on is an entry only; the plan states lie on the route and straight on past the
    lane's end."""
    import hairpin_funnel as HF

    from vanderer_jax.env import towns

    HF.check_geometry()
    town = towns.get_town("town03")
    assert HF.in_funnel(np.array([[37.5, 34.1], [40.0, 30.0]])).all()
    assert not HF.in_funnel(np.array([[40.0, 45.0], [38.3, 57.0], [80.0, 30.0]])).any()
    for frm, to in ((6, 5), (5, 6)):  # the expert's hairpin never enters it
        assert not HF.in_funnel(towns.route_polyline(town, [frm, 0, to], arc_tangent_scale=1.5)).any()
    runs = tmp_path / "runs"
    runs.mkdir()
    stuck = np.tile([60.0, 70.0, -2.3], (200, 1))
    stuck[20:] = [37.5, 34.1, -1.6]  # drives into the funnel at call 20 and stays
    passing = np.tile([60.0, 70.0, -2.3], (200, 1))
    passing[50:54] = [39.0, 36.0, 2.0]  # 4 calls in, then out and on
    passing[54:] = [44.0, 287.0, 1.0]
    for name, p in (("vanderer_town03_s0", stuck), ("random_town03_s3", passing)):
        np.savez(runs / f"{name}.decisions.npz", poses=p.astype(np.float32))
    np.savez(runs / "vanderer_town01_s0.decisions.npz", poses=stuck.astype(np.float32))  # not town03
    rows = {(r["method"], r["seed"]): r for r in HF.scan_runs(str(runs))}
    assert set(rows) == {("vanderer", 0), ("random", 3)}
    assert rows[("vanderer", 0)]["stalled"] and rows[("vanderer", 0)]["first_call"] == 20
    assert rows[("random", 3)]["entered"] and not rows[("random", 3)]["stalled"]
    assert rows[("random", 3)]["calls_in_funnel"] == 4
    states = HF.plan_states()
    assert len(states) == 2 * (len(HF.ROUTE_OFFSETS_M) + len(HF.STRAIGHT_OFFSETS_M))
    for kind, frm, ds, p in states:
        if kind == "straight":  # ds metres on from the approach lane's end, along its last heading
            end = town.lane_polylines[town.lanes_between(frm, 0)[-1]][-1]
            assert np.hypot(*(p[-1, :2] - end)) == pytest.approx(ds, abs=1e-3)
            assert np.allclose(p[:, 2], p[-1, 2])
    assert not any(HF.in_funnel(p[:, :2]).any() for kind, _, _, p in states if kind == "route")
    HF.plot(list(rows.values()), str(tmp_path / "f.png"))
    assert (tmp_path / "f.png").stat().st_size > 0


def test_refit_history_under_a_blind_score_keeps_the_prior_and_under_a_ranking_score_moves():
    """experiments/refit_noise.py's CEM history: with scores independent of the noise the executed
    draws stay at the prior's norm; the same history with a score that prefers +x on the first
    coordinate moves the executed noise there (so the study can see a refit that changes it)."""
    import jax
    import jax.numpy as jnp
    import refit_noise as RN

    from vanderer_jax.config import get_preset

    g = get_preset("cpu").guidance
    dim, calls = 16, 6
    blind = jax.vmap(lambda k: RN.refit_history(k, g, dim, calls))(jax.random.split(jax.random.key(0), 256))
    assert blind.shape == (256, calls + 1, dim)
    norm = np.asarray(jnp.linalg.norm(blind, axis=-1) / np.sqrt(dim))
    assert abs(np.median(norm[:, 0]) - 1.0) < 0.1  # the prior
    assert abs(np.median(norm[:, -1]) - 1.0) < 0.2  # still the prior's after 6 blind calls
    assert abs(float(np.mean(np.asarray(blind)[:, -1, 0]))) < 0.2
    ranked = jax.vmap(lambda k: RN.refit_history(k, g, dim, calls, score_fn=lambda f, _: f[:, 0]))(
        jax.random.split(jax.random.key(1), 64))
    assert float(np.mean(np.asarray(ranked)[:, -1, 0])) > 2.0
