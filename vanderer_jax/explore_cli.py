"""`vanderer explore`: run one exploration with the shipped weights and write a run folder.

Writes metrics.json (area_m2, path_length_m, apl_m, pf_percent, contact_percent, collisions, policy_calls,
nonfinite_calls, nonfinite_frames, bad_action, seconds per call, `partial`, `calls_done`, and the full preset under `config`),
trajectory.npz (positions at every simulation step), decisions.npz (per call: the candidates, their
scores, the executed plan), map.png (top-down map: red path, green start star, blue end star),
progress.json (`calls_done` of `calls`, rewritten at most once a second while the run goes on)
and, with --video, video.mp4 (ego view beside the map).

Bad arguments (unknown town, method, preset or cost; a preset without shipped weights; an --out
that is a file, holds a run or cannot be written) are refused with one line, before JAX loads.
The run folder is created then, before any compute; a run that fails with an error before writing
its results removes the folder again if it created it. Ctrl-C stops the run after the current
policy call (a second Ctrl-C: at once) and writes the calls done so far (metrics.json with
`"partial": true` and `calls_done`, trajectory.npz, decisions.npz, map.png; no video), then exits
with code 130. Ctrl-C before the first call finished leaves only metrics.json (`calls_done` 0).

Compiled programs persist across runs: `vanderer` turns on JAX's persistent compilation cache
(`cli.enable_compilation_cache`: directory $VANDERER_JAX_CACHE, default ~/.cache/vanderer_jax/xla),
so a second run of the same preset and method loads the guided step instead of compiling it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import signal
import sys
import tempfile
import threading
import time
from pathlib import Path

from vanderer_jax import strategies
from vanderer_jax.atomic import atomic_write_json
from vanderer_jax.config import PRESETS, STRATEGIES, cost_spec, get_preset, parse_cost_spec
from vanderer_jax.machine import cpu_name, git_commit, machine_name

LAZY_JAX = True  # cli.main: this module imports JAX itself, after checking its arguments

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"  # as vanderer_jax.weights (which imports JAX)
SHIPPED_NETS = ("vae", "policy", "world_model", "nomad")  # the base (not per-town) weight files


def add_arguments(p):
    p.add_argument("--town", default="town01", help="town01 ... town05")
    p.add_argument("--method", default="vanderer",
                   help=f"guidance strategy: {', '.join(STRATEGIES)} (aliases: {', '.join(strategies.ALIASES)}); "
                        "`vanderer list` describes them")
    p.add_argument("--calls", type=int, default=300, help="policy calls (20 simulation steps each)")
    p.add_argument("--seed", type=int, default=0, help="start pose and sampling seed")
    p.add_argument("--preset", default="cpu", help=" | ".join(PRESETS) + " (weights ship for: "
                   + ", ".join(shipped_presets()) + ")")
    p.add_argument("--cost", default=None,
                   help="VCM cost override COST[+DESCRIPTOR]: paper | match_fraction | unmatched_far | aligned_l2, "
                        "optionally +neighbourhood | +position (bare COST: per-patch descriptor; 'paper' is the "
                        "literal cost; unset: the preset's, unmatched_far+neighbourhood)")
    p.add_argument("--out", required=True, help="run folder to create")
    p.add_argument("--weights", default=None, help="folder of weights (unset: the shipped ones)")
    p.add_argument("--random-init", action="store_true",
                   help="use randomly initialised nets (smoke tests only: NOT a trained agent)")
    p.add_argument("--video", action="store_true", help="also write video.mp4 (ego view beside the map)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing run folder")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


# ----------------------------------------------------------------------------------------------
# Checks before any compute (no JAX)
# ----------------------------------------------------------------------------------------------


def _net_config_matches(stored: dict, want) -> bool:
    """Would weights trained with config `stored` (a manifest's) load into config `want`? The
    fields both know must agree, except those that only change how trained weights are used
    (`INFERENCE_ONLY`) and the VAE's latent scale factor (the trained one replaces the preset's)."""
    free = set(getattr(want, "INFERENCE_ONLY", ())) | {"scale_factor"}
    want = json.loads(json.dumps(dataclasses.asdict(want)))  # tuples -> lists, as in the manifest
    return all(stored[k] == v for k, v in want.items() if k in stored and k not in free)


def shipped_presets(weights_dir=None) -> dict[str, str]:
    """{preset: the preset its shipped weights were trained for}: the presets whose nets the base
    weight files in `weights_dir` (default: the shipped ones) load into, e.g. {"cpu": "cpu",
    "cpu_fast": "cpu"} (cpu_fast runs the cpu preset's nets with a cheaper rollout)."""
    manifests = {}
    for net in SHIPPED_NETS:
        path = Path(weights_dir or WEIGHTS_DIR) / f"{net}.json"
        try:
            manifests[net] = json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    if "vae" not in manifests:
        return {}
    out = {}
    for name in PRESETS:
        cfg = get_preset(name)
        if all(_net_config_matches(m.get("config") or {}, getattr(cfg, net)) for net, m in manifests.items()):
            out[name] = manifests["vae"].get("preset", "?")
    return out


def no_weights_message(preset: str) -> str:
    shipped = ", ".join(shipped_presets()) or "none"
    return (f"no weights ship for preset {preset!r} (they do for: {shipped}); train them on a GPU with "
            f"`bash scripts/device_train.sh --preset {preset}` (or `vanderer collect` then "
            f"`vanderer train NET --preset {preset}`) and pass --weights DIR, or pass --random-init")


def prepare_out_dir(out: str, overwrite: bool) -> bool:
    """Check that `out` can take a run and create it. Returns whether it was created."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"--out {out!r} is a file")
    created = not os.path.exists(out)
    if not created and os.listdir(out) and not overwrite:
        raise ValueError(f"output folder {out!r} already holds a run; pass --overwrite to replace it")
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.TemporaryFile(dir=out):  # writable (os.access does not see read-only mounts as root)
            pass
    except OSError as e:
        if created:
            _remove_empty_tree(out)
        raise ValueError(f"--out {out!r} cannot be written ({e.strerror or e})") from None
    return created


def _remove_empty_tree(out: str) -> None:
    """Remove `out` and the parents makedirs made for it, as long as they are empty."""
    path = os.path.abspath(out)
    while True:
        try:
            os.rmdir(path)
        except OSError:
            return
        path = os.path.dirname(path)


def check_args(args) -> str:
    """Refuse bad arguments with a ValueError (one line). Returns the strategy name."""
    method = strategies.ALIASES.get(args.method, args.method)
    if method not in STRATEGIES:
        raise ValueError(f"unknown method {args.method!r}; choose one of {', '.join(STRATEGIES)}")
    from vanderer_jax.env import towns

    if args.town not in towns.TOWN_NAMES:
        raise ValueError(f"unknown town {args.town!r}; choose one of {', '.join(towns.TOWN_NAMES)}")
    if args.calls < 1:
        raise ValueError("--calls must be >= 1")
    get_preset(args.preset)  # unknown preset -> ValueError naming the presets
    if args.cost:
        parse_cost_spec(args.cost)
    if args.weights is not None:
        if not os.path.isfile(os.path.join(args.weights, "vae.msgpack")):
            raise ValueError(f"--weights {args.weights!r}: no vae.msgpack there")
    elif not args.random_init and args.preset not in shipped_presets():
        raise ValueError(no_weights_message(args.preset))
    return method


# ----------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------


class CtrlC:
    """Ctrl-C during a run, as a context manager (main thread only, and only over Python's own
    SIGINT handler). Until `defer` is set, Ctrl-C raises KeyboardInterrupt at once, and is also
    remembered in `requested` (a library that swallows the exception cannot lose it); with `defer`
    set, the first Ctrl-C only sets `requested` (the loop stops after the current call) and a
    second raises."""

    def __init__(self):
        self.requested = False
        self.defer = False
        self._old = None

    def _handle(self, signum, frame):
        first, self.requested = not self.requested, True
        if not (self.defer and first):
            raise KeyboardInterrupt

    def __enter__(self):
        if threading.current_thread() is threading.main_thread() and \
                signal.getsignal(signal.SIGINT) is signal.default_int_handler:
            self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def check(self) -> None:
        """Raise the KeyboardInterrupt of a Ctrl-C that was swallowed (by a library's bare except)."""
        if self.requested:
            raise KeyboardInterrupt

    def __exit__(self, *exc):
        if self._old is not None:
            signal.signal(signal.SIGINT, self._old)
            self._old = None
        return False


def explore_loop(params, cfg, env, key, num_calls: int, progress: bool = True, record_frames: bool = False,
                 on_call=None, ctrl_c: CtrlC | None = None):
    """`explore.explore_calls` under Ctrl-C handling: the first call (compilation) stops at once,
    later ones after they finish (a second Ctrl-C at once).

    Returns (state, trace, timing, frames, calls_done, interrupted) (`explore.ExploreResult`)."""
    if ctrl_c is None:
        with CtrlC() as ctrl_c:
            return explore_loop(params, cfg, env, key, num_calls, progress, record_frames, on_call, ctrl_c)
    from vanderer_jax import explore

    def after_call(done):
        ctrl_c.defer = True
        if on_call is not None:
            on_call(done)

    return tuple(explore.explore_calls(params, cfg, env, key, num_calls, progress=progress,
                                       record_frames=record_frames, on_call=after_call,
                                       stop=lambda: ctrl_c.requested))


class _Progress:
    """progress.json in the run folder: {"calls_done", "calls"}, at the first call, then at most
    once a second, and at the end."""

    def __init__(self, out: str, calls: int):
        self.path, self.calls, self.last = os.path.join(out, "progress.json"), calls, 0.0

    def __call__(self, done: int, force: bool = False) -> None:
        now = time.monotonic()
        if force or done == 1 or now - self.last >= 1.0:
            atomic_write_json(self.path, {"calls_done": done, "calls": self.calls})
            self.last = now


def _int_or_none(x):
    return int(x) if x is not None and math.isfinite(float(x)) else None


def _setup_and_loop(args, cfg, method, info, progress, ctrl_c):
    """Load (or draw) the nets, build the town, run the loop."""
    import jax

    ctrl_c.check()
    if not jax.config.jax_compilation_cache_dir:
        from vanderer_jax.cli import enable_compilation_cache

        enable_compilation_cache()
    from vanderer_jax import pretrained
    from vanderer_jax.env import make_env

    if args.random_init:
        params = pretrained.random_params(cfg, jax.random.key(args.seed), method)
        weights_note = "random-init"
    else:
        params, cfg, manifests = pretrained.load_params(cfg, method, town=args.town, weights_dir=args.weights)
        weights_note = {k: v.get("sha256", "?")[:16] for k, v in manifests.items()}
    info["weights"] = weights_note
    ctrl_c.check()
    env = make_env(args.town, cfg.env)
    ctrl_c.check()
    t0 = time.perf_counter()
    state, trace, timing, video, done, interrupted = explore_loop(
        params, cfg, env, jax.random.key(args.seed), args.calls, progress=not args.no_progress,
        record_frames=args.video, on_call=progress, ctrl_c=ctrl_c)
    return cfg, state, trace, timing, video, done, interrupted, time.perf_counter() - t0


def run(args) -> int:
    method = check_args(args)
    created = prepare_out_dir(args.out, args.overwrite)
    cfg = get_preset(args.preset)
    g = {"strategy": method}
    if args.cost:
        g.update(parse_cost_spec(args.cost))
    cfg = cfg.replace(guidance=g, env={"town": args.town})
    info = {"town": args.town, "method": method, "seed": args.seed, "preset": cfg.name,
            "cost": cost_spec(cfg.guidance), "calls": args.calls}
    progress = _Progress(args.out, args.calls)
    try:
        with CtrlC() as ctrl_c:
            cfg, state, trace, timing, video, done, interrupted, wall = _setup_and_loop(
                args, cfg, method, info, progress, ctrl_c)
    except KeyboardInterrupt:  # before the loop: loading the nets, building the town
        done, interrupted = 0, True
    except BaseException:
        if created:  # nothing written but progress.json: leave no folder behind
            if os.path.exists(progress.path):
                os.remove(progress.path)
            _remove_empty_tree(args.out)
        raise
    if done == 0:
        atomic_write_json(os.path.join(args.out, "metrics.json"),
                          {"partial": True, "calls_done": 0, **info, **_provenance(cfg)}, indent=2, sort_keys=False)
        print(f"interrupted after 0 of {args.calls} calls; partial results in {args.out}/metrics.json",
              file=sys.stderr)
        return 130
    progress(done, force=True)
    metrics = write_run(args, cfg, info, state, trace, timing, video if not interrupted else None, wall,
                        done, interrupted)
    if interrupted:
        print(f"interrupted after {done} of {args.calls} calls; partial results in {args.out}", file=sys.stderr)
        return 130
    print(json.dumps({k: metrics[k] for k in ("area_m2", "path_length_m", "apl_m", "pf_percent",
                                               "contact_percent", "policy_calls", "policy_call_s_median")}, indent=2))
    print(f"wrote {args.out}/metrics.json, trajectory.npz, decisions.npz, map.png" + (", video.mp4" if args.video else ""))
    return 0


def _provenance(cfg) -> dict:
    jax = sys.modules.get("jax")  # absent, or half imported, when Ctrl-C came during `import jax`
    cache = getattr(getattr(jax, "config", None), "jax_compilation_cache_dir", None)
    try:
        machine = machine_name() if hasattr(jax, "devices") else cpu_name()
    except Exception:
        machine = cpu_name()
    return {"git_commit": git_commit(), "machine": machine,
            # `vanderer` (cli.main) enables JAX's persistent compilation cache (VANDERER_JAX_CACHE,
            # default ~/.cache/vanderer_jax/xla): with a warm cache first_policy_call_s is a cache load
            "compilation_cache_dir": cache,
            "config": json.loads(json.dumps(dataclasses.asdict(cfg)))}


def write_run(args, cfg, info, state, trace, timing, video, wall, done, partial) -> dict:
    """metrics.json, trajectory.npz, decisions.npz, map.png (and video.mp4 when `video`)."""
    import jax
    import numpy as np

    from vanderer_jax import explore
    from vanderer_jax.atomic import atomic_write_bytes
    from vanderer_jax.env import maps, towns
    from vanderer_jax.sweep import decisions_npz

    metrics = explore.summarize(state, trace)
    for k in ("collisions", "policy_calls", "nonfinite_calls", "nonfinite_frames", "bad_action"):  # counts: ints in the JSON
        metrics[k] = _int_or_none(metrics.get(k))
    metrics.update(timing)
    metrics.update({"partial": bool(partial), "calls_done": int(done), **info, "wall_s": wall, **_provenance(cfg)})
    positions = np.asarray(trace.positions).reshape(-1, 2)
    start = np.asarray(trace.start_pose)
    positions = np.concatenate([start[None, :2], positions], axis=0)
    np.savez_compressed(os.path.join(args.out, "trajectory.npz"), positions=positions,
                        poses=np.asarray(trace.poses), waypoints=np.asarray(trace.waypoints),
                        guided=np.asarray(trace.guided), in_collision=np.asarray(trace.in_collision),
                        contact_steps=np.asarray(trace.contact_steps))
    one = jax.tree.map(lambda x: np.asarray(x)[None], trace)  # decisions_npz reads run i of a batch
    atomic_write_bytes(os.path.join(args.out, "decisions.npz"), decisions_npz(one, 0))
    town = towns.get_town(args.town)
    img = maps.draw_map(town, path=positions, start=positions[0], end=positions[-1])
    maps.save_png(img, os.path.join(args.out, "map.png"))
    if args.video and video:
        write_video(os.path.join(args.out, "video.mp4"), video, town, positions, cfg)
    atomic_write_json(os.path.join(args.out, "metrics.json"), metrics, indent=2, sort_keys=False)
    return metrics


def write_video(path, frames, town, positions, cfg, fps=8):
    """Ego view (upscaled) beside the top-down map with the path so far."""
    import cv2
    import numpy as np

    from vanderer_jax.env import maps

    sub = cfg.env.substeps
    side = 400
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"mp4v"), fps, (2 * side, side))
    for i, rgb in enumerate(frames):
        upto = positions[: 1 + (i + 1) * sub]
        m = maps.draw_map(town, path=upto, start=positions[0], end=upto[-1], size_px=side)
        ego = cv2.resize(np.asarray(rgb), (side, side), interpolation=cv2.INTER_NEAREST)
        frame = np.concatenate([ego, cv2.resize(m, (side, side))], axis=1)
        writer.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
    writer.release()


if __name__ == "__main__":
    from vanderer_jax.cli import main

    sys.exit(main(["explore", *sys.argv[1:]]))
