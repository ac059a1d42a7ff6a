"""Shared plumbing of the experiment scripts: arguments, sweeps, aggregation, tables."""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from vanderer_jax import strategies  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402
from vanderer_jax.sweep import RunSpec, run_sweep  # noqa: E402

TOWNS = ("town01", "town02", "town03", "town04", "town05")
# The paper's protocol. Every run drives a fixed distance, the paper's: its Table I gives the same
# Area / APL for every method of a town (3.9 km, 1.97 km in town02), as the paper's "fixed number
# of simulation steps" with consistent waypoint spacing does. Our methods drive 3.1-3.8 m per
# policy call (they differ by 10 % in a town), so a fixed number of calls would give them
# different distances: each run instead stops at the distance (`run_episode(distance_m=...)`).
DISTANCE_M = {"town01": 3940.0, "town02": 1970.0, "town03": 3910.0, "town04": 3930.0, "town05": 3950.0}
# The runs' call cap: a run slower than this (m per call) ends at the cap, short of the distance.
SLOWEST_M_PER_CALL = 2.5
CALLS = {t: int(np.ceil(d / SLOWEST_M_PER_CALL)) for t, d in DISTANCE_M.items()}
# Start poses: 10 per town, the same for every method (a 13 % area effect needs ~35 pairs for
# two standard errors at 300 calls).
SEEDS = tuple(range(10))
HERE = os.path.dirname(os.path.abspath(__file__))


def parser(desc: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=desc)
    p.add_argument("--preset", default="cpu", help="paper | cpu | cpu_fast | tiny")
    p.add_argument("--towns", default=",".join(TOWNS))
    p.add_argument("--seeds", default=",".join(map(str, SEEDS)))
    p.add_argument("--calls", type=int, default=None,
                   help="a fixed number of policy calls per run instead of the distance budget")
    p.add_argument("--distance-fraction", type=float, default=1.0,
                   help="drive this fraction of the paper's distance (quick checks; default the whole)")
    p.add_argument("--processes", type=int, default=1,
                   help="run the sweep as this many processes, one run at a time each, pinned to a "
                        "core each (the cheaper path on a CPU: an unbatched run skips gated work)")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)  # a child of --processes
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


ARCHIVE_MAX_BYTES = 15 * 2 ** 20  # a tracked file stays under 16 MiB (a device call carries 64 MiB)


def runs_archives(folder: str) -> list[str]:
    """`<folder>.txz` and the per-method parts `<folder>.<method>.txz` that exist (pack_runs)."""
    import glob

    base = os.path.normpath(folder)
    return [a for a in [base + ".txz", *sorted(glob.glob(glob.escape(base) + ".*.txz"))] if os.path.exists(a)]


def unpack_runs(folder: str) -> int:
    """Extract the runs of `<folder>.txz` (and its per-method parts) that `folder` lacks; never
    overwrites a run there (a rerun's or --force's newer JSON wins). The finished runs ship as xz
    archives, not loose JSONs (15 MB -> 1.5 MB): a device call carries the whole tracked tree, 64
    MiB at most. Returns the number of runs extracted."""
    parent, name = os.path.split(os.path.normpath(folder))
    n = 0
    for archive in runs_archives(folder):
        n += _unpack_archive(archive, parent, name)
    if n:
        print(f"unpacked {n} runs from {os.path.relpath(runs_archive(folder))}", file=sys.stderr)
    return n


def _unpack_archive(archive: str, parent: str, name: str) -> int:
    import tarfile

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
    return n


def pack_runs(folder: str) -> str:
    """Write every run JSON of `folder`, and its `.decisions.npz`, into `<folder>.txz` (sorted,
    fixed mtimes, so an unchanged folder packs to the same bytes); atomic. Over ARCHIVE_MAX_BYTES,
    one archive per method: the first in `<folder>.txz`, the others in `<folder>.<method>.txz`.
    Run `python experiments/pack_runs.py FOLDER` after a sweep adds runs that should ship."""
    parent, name = os.path.split(os.path.normpath(folder))
    files = sorted(f for f in os.listdir(folder) if f.endswith(".json") or f.endswith(".decisions.npz"))
    if not any(f.endswith(".json") for f in files):
        raise SystemExit(f"no run JSONs in {folder}")
    archive = runs_archive(folder)
    for old in runs_archives(folder)[1:]:
        os.remove(old)  # stale parts of an earlier pack
    _write_archive(archive, folder, name, files)
    if os.path.getsize(archive) > ARCHIVE_MAX_BYTES:
        # too large for one tracked file: one archive per method (run ids are <method>_<town>_s<seed>)
        by_method: dict[str, list[str]] = {}
        for f in files:
            by_method.setdefault(f.split("_town")[0], []).append(f)
        first, *rest = sorted(by_method)
        _write_archive(archive, folder, name, by_method[first])
        for m in rest:
            _write_archive(f"{os.path.normpath(folder)}.{m}.txz", folder, name, by_method[m])
    return archive


def _write_archive(archive: str, folder: str, name: str, files: list[str]) -> None:
    import io
    import tarfile

    tmp = archive + ".tmp"
    with tarfile.open(tmp, "w:xz", preset=9) as tar:
        for f in files:
            with open(os.path.join(folder, f), "rb") as fh:
                data = fh.read()
            info = tarfile.TarInfo(f"{name}/{f}")
            info.size, info.mtime, info.mode = len(data), 0, 0o644
            tar.addfile(info, io.BytesIO(data))
    os.replace(tmp, archive)


def run_length(args, town: str) -> tuple[int, float | None]:
    """(policy calls, distance budget in m or None) of one run in `town` under `args`."""
    if args.calls:
        return args.calls, None
    frac = getattr(args, "distance_fraction", 1.0)
    return int(np.ceil(CALLS[town] * frac)), DISTANCE_M[town] * frac


def _spawn_processes(args) -> None:
    """Rerun this script as `args.processes` children, child i pinned to core i. The children
    share the runs through claim files (`run_sweep(claim=True)`): each run is done by the first
    child that reaches it, and written as it ends, so the sweep resumes run by run."""
    import subprocess

    from vanderer_jax.sweep import clear_claims

    n = args.processes
    clear_claims(runs_dir(args))
    cores = sorted(os.sched_getaffinity(0))
    argv, skip_next = [], False
    for a in sys.argv:  # this command line without its --processes N / --processes=N
        if not skip_next and not a.startswith("--processes"):
            argv.append(a)
        skip_next = a == "--processes"
    procs = []
    for i in range(n):
        cmd = [sys.executable, *argv, "--worker"]
        core = cores[i % len(cores)]
        procs.append(subprocess.Popen(cmd, preexec_fn=lambda c=core: os.sched_setaffinity(0, {c})))
    try:
        codes = [p.wait() for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
        clear_claims(runs_dir(args))
    if any(codes):
        raise SystemExit(f"--processes: child exit codes {codes}; finished runs are kept, rerun to resume")


def sweep(args, methods: list[tuple[str, str | None]]):
    """Run (method, cost) x towns x seeds, grouped by town so each group has one run length.

    With `--processes N` (N > 1) the runs go to N child processes (`_spawn_processes`); this
    process then only reads the finished runs."""
    towns = args.towns.split(",")
    seeds = [int(s) for s in args.seeds.split(",")]
    cfg = get_preset(args.preset)
    if args.calls is not None and args.calls < 1:  # 0 must not silently mean "the default"
        raise SystemExit(f"--calls must be >= 1 (policy calls per run), got {args.calls}")
    frac = getattr(args, "distance_fraction", 1.0)
    if not (np.isfinite(frac) and 0 < frac <= 10):
        raise SystemExit(f"--distance-fraction must be in (0, 10], got {frac}")
    procs = getattr(args, "processes", 1)
    if procs < 1:
        raise SystemExit(f"--processes must be >= 1, got {procs}")
    if procs > 1 and not getattr(args, "report_only", False):
        if getattr(args, "group_towns", False):
            raise SystemExit("--processes runs one run at a time; it cannot be combined with --group-towns")
        _spawn_processes(args)
        args.report_only = True
    worker = getattr(args, "worker", False)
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
    if worker:
        # One run at a time, start pose by start pose (every town and method of seed 0 first), so
        # that an unfinished sweep still holds comparable pairs; the persistent compilation cache
        # makes each (method, town)'s program compile once for both processes.
        from vanderer_jax.cli import enable_compilation_cache

        enable_compilation_cache()
        for s in seeds:
            for town in towns:
                calls, distance = run_length(args, town)
                for m, c in methods:
                    began = time.strftime("%Y-%m-%d %H:%M:%S")
                    for r in run_sweep([RunSpec(m, town, s, c)], cfg, runs_dir(args), calls, force=args.force,
                                       weights_dir=args.weights, random_init=args.random_init,
                                       distance_m=distance, runs_per_batch=1, claim=True, progress=False):
                        if r["date"] < began:
                            continue  # finished earlier, or by the other process
                        mt = r["metrics"]
                        print(f"[pid {os.getpid()}] {r['run_id']}: {mt['area_m2']:.0f} m^2, "
                              f"{mt['path_length_m']:.0f} m in {mt['policy_calls']:.0f} calls, "
                              f"{r['seconds_per_call']:.3f} s/call ({r['date']})", flush=True)
        raise SystemExit(0)  # a worker only runs; the parent process writes the tables
    for town in towns:
        calls, distance = run_length(args, town)
        specs = [RunSpec(m, town, s, c) for m, c in methods for s in seeds]
        results += run_sweep(specs, cfg, runs_dir(args), calls, force=args.force,
                             weights_dir=args.weights, random_init=args.random_init, distance_m=distance)
    return results


def label(method: str, cost: str | None) -> str:
    base = strategies.label(method)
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


def write_report(stem: str, text: str, payload: dict) -> None:
    """`stem`.md (the table) and `stem`.json (the raw numbers) of an experiment; prints both paths."""
    import json

    os.makedirs(os.path.dirname(stem) or ".", exist_ok=True)
    with open(stem + ".md", "w") as f:
        f.write(text)
    with open(stem + ".json", "w") as f:
        json.dump(payload, f, indent=1)
    print(text)
    print(f"wrote {stem}.md and {stem}.json")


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

