"""`vanderer collect`: expert drives in the towns -> sharded `.npz` data set (resumable).

    vanderer collect --towns all --frames 100000 --out data/ [--image-size 128] [--batch 64]
                     [--calls 250] [--seed 0]

Each shard is one batch of `--batch` cars driven `--calls` policy calls by the expert
(`expert.py`), keeping only the collision-free part of every drive. Shard i of town t is
generated from keys derived from (seed, t, i) alone, so a rerun after an interruption keeps the
finished shards (listed in the manifest) and continues with the next ones, producing the same
data as an uninterrupted run. `collect(...)` is the library entry point (the device script calls
it directly).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import time

import jax
import numpy as np

from vanderer_jax.config import EnvConfig
from vanderer_jax.data import dataset as ds
from vanderer_jax.data import expert


def parse_towns(spec: str | list[str]) -> list[str]:
    from vanderer_jax.env.towns import TOWN_NAMES

    if isinstance(spec, str):
        names = list(TOWN_NAMES) if spec.strip() in ("all", "") else [t.strip() for t in spec.split(",") if t.strip()]
    else:
        names = list(spec)
    for t in names:
        if t not in TOWN_NAMES:
            raise ValueError(f"unknown town {t!r}; valid towns: {', '.join(TOWN_NAMES)} (or 'all')")
    if len(set(names)) != len(names):
        raise ValueError(f"towns listed twice: {names}")
    return names


def town_hash(names) -> str:
    """sha256 of the towns' definitions (boxes, colours, road graph, lanes): changes if a town does."""
    from vanderer_jax.env.towns import get_town

    h = hashlib.sha256()
    for n in sorted(names):
        t = get_town(n)
        h.update(n.encode())
        for f in ("boxes", "box_rgb", "box_pattern", "box_collidable", "nodes", "edges",
                  "edge_length", "lane_edge"):
            a = getattr(t, f, None)
            if a is not None:
                h.update(np.ascontiguousarray(np.asarray(a)).tobytes())
    return h.hexdigest()


def make_env(town_names: list[str], env_cfg: EnvConfig, horizon: int = 8):
    """One brax env over all `town_names` (one compiled program serves every town)."""
    from vanderer_jax.env import env as env_mod

    return env_mod.VandererEnv(list(town_names), env_cfg, horizon=horizon)


def round_seed(seed: int, round_index: int, town_id: int) -> int:
    """Seed of the start poses of one town in one round (a pure function of its arguments)."""
    return int(np.random.default_rng([int(seed), int(round_index), int(town_id), 17]).integers(2 ** 31))


def allocate_cars(batch: int, active: list[str]) -> list[str]:
    """Town of every car slot of a batch: the active towns round-robin."""
    if not active:
        raise ValueError("allocate_cars: no active town")
    return [active[i % len(active)] for i in range(batch)]


def collect(out: str, towns: list[str], frames: int, env_cfg: EnvConfig, batch: int = 64,
            calls: int = 250, seed: int = 0, chunk_calls: int = 50, ecfg: expert.ExpertConfig | None = None,
            compress: bool = True, deadline: float | None = None, progress: bool = True,
            env=None, max_rounds: int = 100_000, log=print) -> dict:
    """Collect until every town in `towns` has >= frames / len(towns) kept frames, or until
    `deadline` (a `time.time()` value) passes (the round in flight stops after its current chunk
    of calls; its drives are kept, shorter).

    Round r drives `batch` cars at once, spread round-robin over the towns that still need frames,
    and writes one shard per town (`<town>_<r:05d>.npz`, possibly empty). Every round is a pure
    function of (seed, r, the towns active in it), which are themselves determined by the earlier
    rounds, so a resumed collection equals an uninterrupted one. Returns the manifest."""
    from tqdm.auto import tqdm
    from vanderer_jax.env.towns import TOWN_NAMES, get_town
    from vanderer_jax.data.planner import RoadGraph

    if frames <= 0 or batch <= 0 or calls <= 0:
        raise ValueError(f"frames, batch and calls must be > 0, got {frames}, {batch}, {calls}")
    if batch < len(towns):
        raise ValueError(f"batch={batch} cars cannot cover {len(towns)} towns: every town needs a car per round")
    ecfg = ecfg or expert.ExpertConfig()
    if calls < ecfg.min_drive:
        raise ValueError(f"calls={calls} is shorter than the shortest kept drive ({ecfg.min_drive})")
    os.makedirs(out, exist_ok=True)
    env_dict = json.loads(json.dumps(dataclasses.asdict(env_cfg)))
    settings = {"batch": batch, "calls": calls, "seed": seed, "expert": dataclasses.asdict(ecfg)}
    try:
        manifest = ds.read_manifest(out)
    except FileNotFoundError:
        manifest = ds.new_manifest(env_cfg.image_size, list(TOWN_NAMES), env_dict,
                                   {"collect": settings, "town_hash": town_hash(TOWN_NAMES)})
        ds.write_manifest(out, manifest)
    if manifest["image_size"] != env_cfg.image_size:
        raise ValueError(f"{out} holds {manifest['image_size']}px frames; asked for {env_cfg.image_size}px "
                         "(use another --out)")
    old = manifest.get("collect", {})
    for k in ("seed", "calls", "batch"):
        if old.get(k, settings[k]) != settings[k]:
            raise ValueError(f"{out} was collected with {k}={old.get(k)}; resume with the same "
                             f"--{k} or use another --out")
    # the expert's settings too (route noise, its fade, the junction arcs): a resumed folder must not
    # mix drives of two experts. A field an older manifest lacks had its default then.
    if "expert" in old:
        defaults = dataclasses.asdict(expert.ExpertConfig())
        for k, v in settings["expert"].items():
            was = old["expert"].get(k, defaults[k])
            if was != v:
                raise ValueError(f"{out} was collected with ExpertConfig.{k}={was!r}, asked for {v!r}; "
                                 "resume with the same expert settings or use another --out")
    per_town = int(np.ceil(frames / len(towns)))

    def have(t):
        return sum(r["frames"] for r in manifest["shards"] if r["town"] == t)

    done_rounds = {}
    for r in manifest["shards"]:
        done_rounds.setdefault(r["index"], set()).add(r["town"])
    total = per_town * len(towns)
    bar = tqdm(total=total, initial=sum(min(have(t), per_town) for t in towns), unit="frame",
               desc="collect", disable=not progress)
    env_towns = list(towns)
    town_objs = [get_town(t) for t in env_towns]
    graphs = [RoadGraph.from_town(t) for t in town_objs]
    stats = {t: {"cars": 0, "kept_frames": 0, "cut_drives": 0} for t in towns}
    t_start = time.time()
    rounds_run = 0
    r = 0
    while r < max_rounds:
        active = [t for t in towns if have(t) < per_town]
        if not active:
            break
        if deadline is not None and time.time() > deadline:
            log(f"collect: deadline reached after {rounds_run} rounds")
            break
        slots = allocate_cars(batch, active)
        if set(active) <= done_rounds.get(r, set()):
            r += 1  # this round is on disk already (resumed collection)
            continue
        if env is None:
            env = make_env(env_towns, env_cfg, horizon=ecfg.horizon)
        tids = [manifest["towns"].index(t) for t in active]
        poses = np.zeros((batch, 3), np.float32)
        eidx = np.zeros((batch,), np.int32)
        for t, tid in zip(active, tids):
            sel = [i for i, s_ in enumerate(slots) if s_ == t]
            poses[sel] = expert.start_poses(town_objs[env_towns.index(t)], round_seed(seed, r, tid), len(sel))
            eidx[sel] = env_towns.index(t)
        rng = np.random.default_rng([int(seed), int(r), 4242])
        bar.set_postfix_str(f"round {r}: {', '.join(active)}")
        t_round = time.time()
        rgb, pose, alive, _ = expert.drive_batch(env, town_objs, eidx, poses, calls, ecfg, rng,
                                                 env_cfg=env_cfg, chunk_calls=chunk_calls, graphs=graphs,
                                                 deadline=deadline,
                                                 on_chunk=None if progress else (lambda d: log(
                                                     f"collect:   round {r}: {d}/{calls} calls, "
                                                     f"{time.time() - t_round:.1f}s")))
        for t, tid in zip(active, tids):
            sel = np.array([i for i, s_ in enumerate(slots) if s_ == t])
            kept = expert.cut_drives(rgb[:, sel], pose[:, sel], alive[:, sel], ecfg)
            # drive id = round * batch + car slot: unique within the town
            kept["drive"] = (r * batch + sel[kept["drive"]]).astype(np.int32)
            rec = ds.write_shard(out, t, r, tid, kept["frames"], kept["poses"], kept["drive"],
                                 kept["step"], compress=compress)
            before = have(t)
            manifest = ds.add_shard(manifest, rec)
            bar.update(max(0, min(have(t), per_town) - min(before, per_town)))
            st = stats[t]
            st["cars"] += len(sel)
            st["kept_frames"] += rec["frames"]
            st["cut_drives"] += int(np.sum(~alive[:, sel].all(0)))  # ended by a collision / stall / detour
            st["calls"] = int(rgb.shape[0])
        ds.write_manifest(out, manifest)
        if not progress:
            log(f"collect: round {r} ({len(active)} towns, {batch} cars x {rgb.shape[0]} calls) in "
                f"{time.time() - t_round:.1f}s; kept {sum(have(t) for t in towns)} frames so far")
        rounds_run += 1
        r += 1
    bar.close()
    manifest = dict(manifest)
    manifest["last_run"] = {"rounds": rounds_run, "seconds": round(time.time() - t_start, 2), "towns": stats}
    ds.write_manifest(out, manifest)
    return manifest


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--towns", default="all", help="comma-separated town names or 'all'")
    p.add_argument("--frames", type=int, default=100_000, help="total frames to collect (split evenly over towns)")
    p.add_argument("--out", required=True, help="data directory (created; a rerun resumes)")
    p.add_argument("--image-size", type=int, default=128)
    p.add_argument("--batch", type=int, default=64, help="cars driven at once (one shard)")
    p.add_argument("--calls", type=int, default=250, help="policy calls per drive")
    p.add_argument("--chunk-calls", type=int, default=50, help="calls per compiled scan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lateral-noise", type=float, default=0.0, metavar="M",
                   help="noise injection: std (m) of the expert's smooth sideways shift of its route (0: none)")
    p.add_argument("--no-compress", action="store_true", help="write uncompressed shards (faster, larger)")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    towns = parse_towns(args.towns)
    env_cfg = EnvConfig(image_size=args.image_size)
    t0 = time.time()
    m = collect(args.out, towns, args.frames, env_cfg, batch=args.batch, calls=args.calls, seed=args.seed,
                chunk_calls=args.chunk_calls, compress=not args.no_compress, progress=not args.quiet,
                ecfg=expert.ExpertConfig(lateral_noise_m=args.lateral_noise))
    dt = time.time() - t0
    for t, v in sorted(m.get("per_town", {}).items()):
        print(f"{t}: {v['frames']} frames in {v['drives']} drives ({v['shards']} shards)")
    print(f"{m['frames']} frames, content hash {m['content_hash'][:16]}, {dt:.1f} s, device {jax.devices()[0].device_kind}")
    return 0
