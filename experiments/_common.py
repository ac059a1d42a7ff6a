"""Shared plumbing of the experiment scripts: arguments, sweeps, aggregation, tables."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vanderer_jax.config import get_preset  # noqa: E402
from vanderer_jax.sweep import RunSpec, run_sweep  # noqa: E402

TOWNS = ("town01", "town02", "town03", "town04", "town05")
SEEDS = (0, 1, 2)
# Policy calls per town (~1 s each): long enough that no town is close to fully explored.
CALLS = {"town01": 300, "town02": 200, "town03": 400, "town04": 400, "town05": 400}
LABELS = {
    "nomad": "NoMaD", "rnd": "DP-RND", "random": "NoMaD*", "greedy": "greedy (w/o guidance)",
    "vanderer": "VANDERER", "no_frm": "w/o FRM", "no_dp": "w/o DP", "grad": "gradient guidance",
    "vanderer_nomad": "VANDERER on NoMaD's policy (extra)",
    "oracle_wm": "oracle world model (diagnostic)", "oracle_novelty": "oracle novelty (diagnostic)",
    "oracle_path": "oracle unvisited path cells (diagnostic)",
}
HERE = os.path.dirname(os.path.abspath(__file__))


def parser(desc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=desc)
    p.add_argument("--preset", default="cpu", help="paper | cpu | cpu_fast | tiny")
    p.add_argument("--towns", default=",".join(TOWNS))
    p.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    p.add_argument("--calls", type=int, default=None, help="override the per-town policy calls")
    p.add_argument("--runs", default=None, help="folder of per-run JSONs (default experiments/results/runs_<preset>)")
    p.add_argument("--weights", default=None, help="weights folder (default: shipped)")
    p.add_argument("--random-init", action="store_true", help="untrained nets (smoke test only)")
    p.add_argument("--force", action="store_true", help="redo finished runs")
    p.add_argument("--report-only", action="store_true",
                   help="run nothing: build the tables from the finished runs in the runs folder")
    p.add_argument("--group-towns", action="store_true",
                   help="with --calls: run each method's towns as ONE batched program (one compile per method)")
    p.add_argument("--tag", default="",
                   help="suffix of the output files' names, e.g. _300: results/<name>_<preset><tag>.md")
    return p


def shrink_png(path: str, colors: int = 128) -> None:
    """Rewrite a figure as a palette PNG (3-4x smaller; plots and maps have few colours): a device
    call carries the whole tracked tree, 64 MiB at most, and the weights take most of it."""
    from PIL import Image  # matplotlib's own dependency

    img = Image.open(path).convert("RGB")
    img.quantize(colors=colors, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)


def result_file(args, name: str, ext: str | None = None) -> str:
    """experiments/results/<name>_<preset><tag>[.<ext>] (no ext: a folder): the tag keeps, e.g.,
    a 300-call figure beside the 100-call one."""
    return os.path.join(HERE, "results", f"{name}_{args.preset}{args.tag}" + (f".{ext}" if ext else ""))


def runs_dir(args) -> str:
    """The folder of per-run JSONs, with the runs its archive ships unpacked into it."""
    folder = args.runs or os.path.join(HERE, "results", f"runs_{args.preset}")
    unpack_runs(folder)
    return folder


def runs_archive(folder: str) -> str:
    return os.path.normpath(folder) + ".txz"


def unpack_runs(folder: str) -> int:
    """Extract the runs of `<folder>.txz` that `folder` lacks; never overwrites a run there (a
    rerun's or --force's newer JSON wins). The finished runs ship as xz archives, not loose JSONs
    (15 MB -> 1.5 MB): a device call carries the whole tracked tree, 64 MiB at most. Returns the
    number of runs extracted."""
    import tarfile

    archive = runs_archive(folder)
    if not os.path.exists(archive):
        return 0
    parent, name = os.path.split(os.path.normpath(folder))
    n = 0
    with tarfile.open(archive, "r:xz") as tar:
        for m in tar.getmembers():
            parts = m.name.split("/")
            if not m.isfile() or parts[0] != name or ".." in parts:
                continue  # only regular files under <name>/
            dest = os.path.join(parent, m.name)
            if os.path.exists(dest):
                continue
            os.makedirs(os.path.dirname(dest), exist_ok=True)
            data = tar.extractfile(m).read()
            tmp = dest + ".tmp"
            with open(tmp, "wb") as f:
                f.write(data)
            os.replace(tmp, dest)  # a run file is whole or absent, as the sweep writes them
            n += 1
    if n:
        print(f"unpacked {n} runs from {os.path.relpath(archive)}", file=sys.stderr)
    return n


def pack_runs(folder: str) -> str:
    """Write every run JSON of `folder`, and its `.decisions.npz`, into `<folder>.txz` (sorted,
    fixed mtimes, so an unchanged folder packs to the same bytes); atomic. Run `python experiments/pack_runs.py FOLDER` after a
    sweep adds runs that should ship."""
    import io
    import tarfile

    parent, name = os.path.split(os.path.normpath(folder))
    files = sorted(f for f in os.listdir(folder) if f.endswith(".json") or f.endswith(".decisions.npz"))
    if not any(f.endswith(".json") for f in files):
        raise SystemExit(f"no run JSONs in {folder}")
    archive = runs_archive(folder)
    tmp = archive + ".tmp"
    with tarfile.open(tmp, "w:xz", preset=9) as tar:
        for f in files:
            with open(os.path.join(folder, f), "rb") as fh:
                data = fh.read()
            info = tarfile.TarInfo(f"{name}/{f}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, archive)
    return archive


def sweep(args, methods: list[tuple[str, str | None]]):
    """Run (method, cost) x towns x seeds, grouped by town so each group has one call count."""
    towns = args.towns.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    cfg = get_preset(args.preset)
    if args.calls is not None and args.calls < 1:  # 0 must not silently mean "the default"
        raise SystemExit(f"--calls must be >= 1 (policy calls per run), got {args.calls}")
    results = []
    if getattr(args, "report_only", False):
        from vanderer_jax.sweep import read_result, result_path
        for m, c in methods:
            for t in towns:
                for s in seeds:
                    res = read_result(result_path(runs_dir(args), RunSpec(m, t, s, c)))  # None: missing/unreadable
                    if res is not None:
                        results.append(res)
        return results
    if getattr(args, "group_towns", False):
        if not args.calls:
            raise SystemExit("--group-towns needs --calls (one call count for every town)")
        specs = [RunSpec(m, t, s, c) for m, c in methods for t in towns for s in seeds]
        return run_sweep(specs, cfg, runs_dir(args), args.calls, force=args.force,
                         weights_dir=args.weights, random_init=args.random_init, group_towns=True)
    for town in towns:
        calls = args.calls or CALLS[town]
        specs = [RunSpec(m, town, s, c) for m, c in methods for s in seeds]
        results += run_sweep(specs, cfg, runs_dir(args), calls, force=args.force,
                             weights_dir=args.weights, random_init=args.random_init)
    return results


def label(method: str, cost: str | None) -> str:
    base = LABELS.get(method, method)
    return f"{base} [{cost} cost]" if cost else base


def group(results, method, cost, town):
    """The results of one (method, cost override, town), over seeds."""
    prefix = RunSpec(method, town, 0, cost).run_id[: -len("_s0")]
    return [r for r in results if r["run_id"].rsplit("_s", 1)[0] == prefix]


def mean_std(vals):
    vals = np.asarray(vals, float)
    return (float(vals.mean()), float(vals.std())) if len(vals) else (float("nan"), float("nan"))


def fmt(ms, digits=0):
    m, s = ms
    if np.isnan(m):
        return "not run"
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def write_text(path: str, text: str) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(text)
    print(text)
    print(f"wrote {path}")


def step_latency(cfg, repeats: int = 5) -> float:
    """Median seconds of one jitted guided step of `cfg`'s strategy, single environment, after a
    warm-up call (compile apart). Random nets of the preset's sizes (latency does not depend on
    the weights), a database marked full (the worst case for matching)."""
    import time

    import jax
    import jax.numpy as jnp

    from vanderer_jax import guidance, pretrained

    params = pretrained.random_params(cfg, jax.random.key(0), cfg.guidance.strategy)
    fn = guidance.make_guided_step(cfg)
    s = cfg.vae.image_size
    frames = jnp.zeros((cfg.policy.context_frames, s, s, 3), jnp.uint8)
    mem = guidance.init_memory(params, cfg)
    mem = mem._replace(valid=jnp.ones_like(mem.valid))
    jax.block_until_ready(fn(params, frames, mem, jax.random.key(0)))
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(params, frames, mem, jax.random.key(i)))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))

