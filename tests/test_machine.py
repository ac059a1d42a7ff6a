"""The machine facts that benchmarks print and runs store, and the A/B matching benchmark."""

import os
import subprocess
import sys

from vanderer_jax.machine import cpu_steal_s, machine_name

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_cpu_steal_reads_the_steal_field(tmp_path):
    stat = tmp_path / "stat"
    hz = os.sysconf("SC_CLK_TCK")
    stat.write_text(f"cpu  100 0 50 900 3 0 1 {7 * hz} 0 0\ncpu0 50 0 25 450 1 0 0 0 0 0\n")
    assert cpu_steal_s(str(stat)) == 7.0
    stat.write_text("intr 1 2 3\n")  # not a cpu line
    assert cpu_steal_s(str(stat)) is None
    assert cpu_steal_s(str(tmp_path / "missing")) is None
    here = cpu_steal_s()
    assert here is None or here >= 0


def test_machine_name_names_the_platform():
    import jax

    assert machine_name().startswith(jax.devices()[0].platform + ":")


def test_matching_ab_runs_and_agrees_with_itself(tmp_path):
    out = tmp_path / "ab.json"
    mod = os.path.join(ROOT, "vanderer_jax", "matching.py")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "matching_ab.py"), "--old", mod,
                        "--rounds", "2", "--n", "2", "--m", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    import json

    d = json.load(open(out))
    assert d["max_abs_diff"] == 0.0  # the same module on both sides
    assert set(d["summary"]) == {"old", "new"}
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "matching_ab.py"), "--old",
                        str(tmp_path / "nope.py")], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "no such file" in r.stderr


def test_matching_ab_pair_batches_agree(tmp_path):
    """--pair-batches: this checkout's novelty at several tile sizes gives the same values."""
    import json

    out = tmp_path / "pb.json"
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "matching_ab.py"), "--pair-batches",
                        "4,1", "--rounds", "2", "--n", "2", "--m", "4", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.load(open(out))
    assert set(d["summary"]) == {"pair_batch=4", "pair_batch=1"} and d["reference"] == "pair_batch=4"
    assert d["max_abs_diff"]["pair_batch=1"] <= 1e-5
    r = subprocess.run([sys.executable, os.path.join(ROOT, "benchmarks", "matching_ab.py"), "--pair-batches",
                        "0"], capture_output=True, text=True, timeout=120)
    assert r.returncode != 0 and "positive" in r.stderr


def test_preset_ab_times_variants_and_parses_overrides(tmp_path):
    """benchmarks/ab.py: variants are presets with SECTION.FIELD=VALUE overrides, the first
    is the reference (paired ratio 1), and a malformed override is refused with its text."""
    import json

    sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
    import ab as preset_ab

    cfg = preset_ab.parse_variant("tiny:guidance.db_capacity=4,world_model.sample_steps=1")
    assert cfg.name == "tiny" and cfg.guidance.db_capacity == 4 and cfg.world_model.sample_steps == 1
    assert cfg.guidance.strategy == "vanderer" and cfg.guidance.variance_threshold == 0.0
    import pytest
    with pytest.raises(SystemExit, match="db_capacity"):
        preset_ab.parse_variant("tiny:db_capacity=4")
    with pytest.raises(ValueError, match="db_capacity"):
        preset_ab.parse_variant("tiny:guidance.db_capacity=0")  # the config's own validation

    out = tmp_path / "ab.json"
    preset_ab.main(["--variants", "tiny;tiny:guidance.db_capacity=4", "--rounds", "2", "--out", str(out)])
    d = json.load(open(out))
    assert list(d["results"]) == ["tiny", "tiny:guidance.db_capacity=4"]
    assert d["results"]["tiny"]["paired_ratio"] == 1.0
    assert all(len(t) == 2 and min(t) > 0 for t in d["times_ms"].values())
