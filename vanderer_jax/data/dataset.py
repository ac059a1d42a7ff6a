"""Expert driving data on disk, and the samplers that turn it into training batches.

On disk (a data directory)
--------------------------
* Shards `<town>_<index:05d>.npz` (numpy, no pickle), each holding whole drives:
    frames  uint8   (n, S, S, 3)   the RGB frame at every policy call
    poses   float32 (n, 3)         car pose (x, y, yaw) at that frame (world frame, m / rad)
    drive   int32   (n,)           drive id, unique within the town
    step    int32   (n,)           policy-call index within the drive (consecutive)
    town_id int32   ()             index of the town in `manifest["towns"]`
* `manifest.json`: format version, image size, the env config, per-shard records (file, town,
  frames, drives, sha256 of the shard's arrays) and `content_hash` over all shards. Shards and the
  manifest are written atomically (temp file + `os.replace`), so an interrupted writer leaves
  either the old or the new file, never a torn one.

Samples (all pure jnp, jittable; data can sit on the device)
-------------------------------------------------------------
Frames are one policy call apart. A *window* is anchored at a current frame i with
`context_frames - 1` previous frames and `horizon` future frames in the same drive
(`window_index`), so no sample ever crosses a drive boundary.

* policy sample: context (C, ...) oldest first, the current frame last, and the next H waypoint
  deltas in the current robot frame, NoMaD's way: positions of frames i+1..i+H in the robot frame
  of frame i, per-step deltas, divided by the waypoint spacing, then min/max-normalised to [-1, 1]
  with `action_min/max` (`normalize_deltas`).
* world-model pair: context (C, ...), action (dx, dy, dyaw) of the target pose in the current
  robot frame (metres, metres, radians), offset k ~ U{1..max_offset} (as NWM), target frame i+k.
  dyaw is by default the chord direction atan2(dy, dx), exactly what `world_model.rollout_actions`
  feeds the model at planning time (DESIGN.md: "dyaw = atan2(dy, dx) of the step"), so training
  and use agree; `yaw_mode="pose"` gives the true relative yaw instead.

Held-out split: by drive, the last `val_fraction` of each town's drives (by drive id).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import os
from typing import Iterable

import jax
import jax.numpy as jnp
import numpy as np

from vanderer_jax.atomic import atomic_write, atomic_write_json

FORMAT = "vanderer-expert-v1"
MANIFEST = "manifest.json"


# ----------------------------------------------------------------------------- writing


def shard_name(town: str, index: int) -> str:
    return f"{town}_{int(index):05d}.npz"


def arrays_hash(arrays: dict[str, np.ndarray]) -> str:
    """sha256 over the arrays' names, dtypes, shapes and bytes (order-independent of dict order)."""
    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode())
        h.update(str(a.dtype).encode())
        h.update(str(a.shape).encode())
        if a.size:  # an empty shard's arrays have no bytes (and memoryview refuses to cast them)
            h.update(memoryview(a).cast("B"))
    return h.hexdigest()


def validate_shard_arrays(frames, poses, drive, step) -> None:
    n = frames.shape[0]
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[1] != frames.shape[2]:
        raise ValueError(f"frames must be uint8 (n, S, S, 3), got {frames.dtype} {frames.shape}")
    if poses.shape != (n, 3):
        raise ValueError(f"poses must be ({n}, 3), got {poses.shape}")
    if drive.shape != (n,) or step.shape != (n,):
        raise ValueError(f"drive and step must be ({n},), got {drive.shape} and {step.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError("poses contain non-finite values")


def write_shard(data_dir: str, town: str, index: int, town_id: int, frames, poses, drive, step,
                compress: bool = False) -> dict:
    """Write one shard atomically; return its manifest record (does not touch the manifest)."""
    arrays = {
        "frames": np.ascontiguousarray(frames, np.uint8),
        "poses": np.ascontiguousarray(poses, np.float32),
        "drive": np.ascontiguousarray(drive, np.int32),
        "step": np.ascontiguousarray(step, np.int32),
        "town_id": np.asarray(town_id, np.int32),
    }
    validate_shard_arrays(arrays["frames"], arrays["poses"], arrays["drive"], arrays["step"])
    name = shard_name(town, index)
    save = np.savez_compressed if compress else np.savez
    atomic_write(os.path.join(data_dir, name), lambda f: save(f, **arrays))
    return {"file": name, "town": town, "index": int(index), "town_id": int(town_id),
            "frames": int(arrays["frames"].shape[0]),
            "drives": int(np.unique(arrays["drive"]).size),
            "sha256": arrays_hash(arrays)}


def content_hash(shards: Iterable[dict]) -> str:
    h = hashlib.sha256()
    for rec in sorted(shards, key=lambda r: r["file"]):
        h.update(f"{rec['file']}:{rec['sha256']};".encode())
    return h.hexdigest()


def new_manifest(image_size: int, towns: list[str], env_config: dict | None = None,
                 extra: dict | None = None) -> dict:
    m = {"format": FORMAT, "image_size": int(image_size), "towns": list(towns),
         "env": dict(env_config or {}), "shards": [], "frames": 0, "drives": 0,
         "content_hash": content_hash([])}
    m.update(extra or {})
    return m


def add_shard(manifest: dict, record: dict) -> dict:
    """A new manifest with `record` added (replacing a record of the same file) and totals updated."""
    m = dict(manifest)
    shards = [r for r in m["shards"] if r["file"] != record["file"]] + [record]
    shards.sort(key=lambda r: r["file"])
    m["shards"] = shards
    m["frames"] = int(sum(r["frames"] for r in shards))
    m["drives"] = int(sum(r["drives"] for r in shards))
    per_town: dict[str, dict] = {}
    for r in shards:
        t = per_town.setdefault(r["town"], {"frames": 0, "drives": 0, "shards": 0})
        t["frames"] += r["frames"]
        t["drives"] += r["drives"]
        t["shards"] += 1
    m["per_town"] = per_town
    m["content_hash"] = content_hash(shards)
    return m


def read_manifest(data_dir: str) -> dict:
    path = os.path.join(data_dir, MANIFEST)
    if not os.path.isdir(data_dir):
        raise FileNotFoundError(f"data directory {data_dir!r} does not exist (run `vanderer collect` first)")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} not found: {data_dir!r} is not a collected data directory "
                                f"(run `vanderer collect --out {data_dir}`)")
    with open(path) as f:
        m = json.load(f)
    if m.get("format") != FORMAT:
        raise ValueError(f"{path}: format {m.get('format')!r}, expected {FORMAT!r}")
    return m


def write_manifest(data_dir: str, manifest: dict) -> None:
    atomic_write_json(os.path.join(data_dir, MANIFEST), manifest)


# ----------------------------------------------------------------------------- reading


@dataclasses.dataclass
class ExpertData:
    """All frames of some drives, sorted by (town, drive, step); drives are contiguous."""

    frames: np.ndarray  # (N, S, S, 3) uint8
    poses: np.ndarray  # (N, 3) float32
    drive: np.ndarray  # (N,) int64, globally unique (town_id * 2**20 + drive)
    step: np.ndarray  # (N,) int32
    town: np.ndarray  # (N,) int32 index into town_names
    town_names: tuple[str, ...]
    content_hash: str

    def __len__(self) -> int:
        return int(self.frames.shape[0])

    @property
    def num_drives(self) -> int:
        return int(np.unique(self.drive).size)

    def select(self, mask: np.ndarray) -> "ExpertData":
        return dataclasses.replace(self, frames=self.frames[mask], poses=self.poses[mask],
                                   drive=self.drive[mask], step=self.step[mask], town=self.town[mask])

    def town_mask(self, town: str) -> np.ndarray:
        if town not in self.town_names:
            raise ValueError(f"town {town!r} not in this data set (has {list(self.town_names)})")
        return self.town == self.town_names.index(town)


DRIVE_STRIDE = 2 ** 20


def load_shard(path: str) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_expert_data(data_dir: str, towns: Iterable[str] | None = None, split: str = "all",
                     val_fraction: float = 0.1, verify: bool = False) -> ExpertData:
    """Load the shards of `towns` (default all) and return the `split` ("all", "train", "val")."""
    if split not in ("all", "train", "val"):
        raise ValueError(f"split must be 'all', 'train' or 'val', got {split!r}")
    m = read_manifest(data_dir)
    names = tuple(m["towns"])
    want = list(names) if towns is None else list(towns)
    for t in want:
        if t not in names:
            raise ValueError(f"town {t!r} is not in {data_dir} (has {list(names)})")
    recs = [r for r in m["shards"] if r["town"] in want]
    if not recs:
        raise ValueError(f"no shards for towns {want} in {data_dir}")
    parts = []
    for r in recs:
        path = os.path.join(data_dir, r["file"])
        if not os.path.exists(path):
            raise FileNotFoundError(f"shard {path} listed in the manifest is missing")
        a = load_shard(path)
        if verify and arrays_hash(a) != r["sha256"]:
            raise ValueError(f"shard {path}: content does not match its manifest hash")
        tid = int(a["town_id"])
        a["gdrive"] = tid * DRIVE_STRIDE + a["drive"].astype(np.int64)
        a["town"] = np.full(a["drive"].shape, tid, np.int32)
        parts.append(a)
    cat = {k: np.concatenate([p[k] for p in parts]) for k in ("frames", "poses", "gdrive", "step", "town")}
    order = np.lexsort((cat["step"], cat["gdrive"]))
    data = ExpertData(frames=cat["frames"][order], poses=cat["poses"][order].astype(np.float32),
                      drive=cat["gdrive"][order], step=cat["step"][order].astype(np.int32),
                      town=cat["town"][order], town_names=names, content_hash=m["content_hash"])
    if split == "all":
        return data
    val = val_drive_mask(data.drive, data.town, val_fraction)
    return data.select(val if split == "val" else ~val)


def val_drive_mask(drive: np.ndarray, town: np.ndarray, val_fraction: float) -> np.ndarray:
    """Per frame: does it belong to the held-out drives (the last `val_fraction` of each town's
    drives by id; none when a town has a single drive)?"""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    out = np.zeros(drive.shape, bool)
    for t in np.unique(town):
        ids = np.unique(drive[town == t])
        n_val = int(math.ceil(val_fraction * ids.size)) if ids.size > 1 else 0
        n_val = min(n_val, ids.size - 1)
        if n_val > 0:
            out |= np.isin(drive, ids[-n_val:]) & (town == t)
    return out


def window_index(drive: np.ndarray, step: np.ndarray, context_frames: int, horizon: int
                 ) -> np.ndarray:
    """Indices i of frames with `context_frames - 1` previous and `horizon` next frames in the
    same drive at consecutive steps (arrays sorted by (drive, step)). int32 (M,)."""
    drive = np.asarray(drive)
    step = np.asarray(step, np.int64)
    n = drive.shape[0]
    back, fwd = context_frames - 1, horizon
    if back < 0 or fwd < 0:
        raise ValueError("context_frames must be >= 1 and horizon >= 0")
    if n < back + fwd + 1:
        return np.zeros((0,), np.int32)
    i = np.arange(back, n - fwd)
    ok = (drive[i - back] == drive[i + fwd]) & (step[i + fwd] - step[i - back] == back + fwd)
    return i[ok].astype(np.int32)


# ----------------------------------------------------------------------------- actions


def wrap_angle(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def relative_pose(pose0, pose1):
    """Pose1 in the robot frame of pose0: (..., 3) -> (..., 3) (dx forward, dy left, dyaw)."""
    c, s = jnp.cos(pose0[..., 2]), jnp.sin(pose0[..., 2])
    dx = pose1[..., 0] - pose0[..., 0]
    dy = pose1[..., 1] - pose0[..., 1]
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose1[..., 2] - pose0[..., 2])], -1)


def future_deltas(poses_window, spacing: float):
    """(..., H+1, 3) poses (current first) -> (..., H, 2) per-step deltas of the future positions in
    the current robot frame, divided by the waypoint spacing (NoMaD's unnormalised actions)."""
    rel = relative_pose(poses_window[..., :1, :], poses_window)[..., :2]  # (..., H+1, 2), rel[0] = 0
    return (rel[..., 1:, :] - rel[..., :-1, :]) / spacing


def normalize_deltas(deltas, action_min, action_max):
    """NoMaD's `normalize_data`: (x - min) / (max - min) * 2 - 1, per coordinate."""
    lo = jnp.asarray(action_min, jnp.float32)
    hi = jnp.asarray(action_max, jnp.float32)
    return (deltas - lo) / (hi - lo) * 2.0 - 1.0


def unnormalize_deltas(actions, action_min, action_max):
    lo = jnp.asarray(action_min, jnp.float32)
    hi = jnp.asarray(action_max, jnp.float32)
    return (actions + 1.0) / 2.0 * (hi - lo) + lo


def policy_actions(poses_window, pcfg):
    """(..., H+1, 3) poses -> (..., H, 2) normalised actions for a PolicyConfig/NoMaDConfig."""
    d = future_deltas(poses_window, pcfg.waypoint_spacing)
    return normalize_deltas(d, pcfg.action_min, pcfg.action_max)


# ----------------------------------------------------------------------------- samplers


def _gather_context(obs, i, context_frames: int):
    offs = np.arange(-(context_frames - 1), 1)  # numpy: host arrays stay on the host, traced ones traced
    return obs[i[:, None] + offs]  # (B, C, ...)


def sample_policy_batch(key, obs, poses, index, batch_size: int, pcfg, futures=None):
    """Random policy samples. obs (N, ...) frames or latents, poses (N, 3), index (M,) from
    `window_index(..., pcfg.context_frames, >= pcfg.horizon)`. The labels are the next
    `horizon` poses, or, if `futures` (N, >= horizon + 1, 3) is given, each frame's own label
    window (`recovery.recovery_futures`). Returns (context (B, C, ...) oldest first, actions
    (B, H, 2) normalised)."""
    j = jax.random.randint(key, (batch_size,), 0, index.shape[0])
    i = index[j]
    return _gather_context(obs, i, pcfg.context_frames), window_actions(poses, i, pcfg, futures)


def window_actions(poses, i, pcfg, futures=None):
    """Normalised actions (B, H, 2) of the windows at frames i (B,): the next `horizon` poses, or
    each frame's own label window in `futures` (N, >= horizon + 1, 3)."""
    if futures is None:
        fut = poses[i[:, None] + jnp.arange(0, pcfg.horizon + 1)]
    else:
        fut = futures[i, : pcfg.horizon + 1]
    return policy_actions(fut, pcfg)


def sample_feature_batch(key, features, poses, index, batch_size: int, pcfg, futures=None):
    """`sample_policy_batch` for a frozen context encoder: features (N, D) holds each window's
    encoded context at its current frame (rows of frames that end no window are unused).
    Returns (features (B, D), actions (B, H, 2) normalised)."""
    j = jax.random.randint(key, (batch_size,), 0, index.shape[0])
    i = index[j]
    return features[i], window_actions(poses, i, pcfg, futures)


def wm_action(pose0, pose1, yaw_mode: str = "chord"):
    """World-model action of the target pose1 seen from pose0: (dx, dy) in pose0's robot frame
    and dyaw = the chord direction atan2(dy, dx) ("chord": what `world_model.rollout_actions`
    feeds at planning time, DESIGN.md's choice) or the true relative yaw ("pose")."""
    rel = relative_pose(pose0, pose1)
    if yaw_mode == "pose":
        return rel
    if yaw_mode != "chord":
        raise ValueError(f"yaw_mode must be 'chord' or 'pose', got {yaw_mode!r}")
    dx, dy = rel[..., 0], rel[..., 1]
    ok = dx * dx + dy * dy > 1e-12
    yaw = jnp.where(ok, jnp.arctan2(jnp.where(ok, dy, 0.0), jnp.where(ok, dx, 1.0)), 0.0)
    return jnp.stack([dx, dy, yaw], -1)


def sample_wm_batch(key, latents, poses, index, batch_size: int, context_frames: int, max_offset: int,
                    yaw_mode: str = "chord"):
    """Random world-model pairs: (context (B, C, ...), action (B, 3), offset (B,) int32 in
    1..max_offset, target (B, ...)). `index` from `window_index(..., context_frames, >= max_offset)`."""
    k1, k2 = jax.random.split(key)
    j = jax.random.randint(k1, (batch_size,), 0, index.shape[0])
    i = index[j]
    off = jax.random.randint(k2, (batch_size,), 1, max_offset + 1)
    ctx = _gather_context(latents, i, context_frames)
    action = wm_action(poses[i], poses[i + off], yaw_mode)
    return ctx, action, off.astype(jnp.int32), latents[i + off]


def sample_frames(key, frames, batch_size: int, index=None):
    """Random single frames (VAE training); `index` restricts to some frames."""
    n = frames.shape[0] if index is None else index.shape[0]
    j = jax.random.randint(key, (batch_size,), 0, n)
    return frames[j if index is None else index[j]]


def iterate_policy_batches(data: ExpertData, pcfg, batch_size: int, key, obs=None):
    """Host-side generator of policy batches from `data` (numpy in, jnp out), for scripts."""
    idx = jnp.asarray(window_index(data.drive, data.step, pcfg.context_frames, pcfg.horizon))
    if idx.shape[0] == 0:
        raise ValueError("no complete windows in the data (drives too short?)")
    obs = jnp.asarray(data.frames if obs is None else obs)
    poses = jnp.asarray(data.poses)
    fn = jax.jit(sample_policy_batch, static_argnums=(4, 5))
    while True:
        key, k = jax.random.split(key)
        yield fn(k, obs, poses, idx, batch_size, pcfg)


def iterate_wm_batches(data: ExpertData, latents, batch_size: int, key, context_frames: int = 4,
                       max_offset: int = 8, yaw_mode: str = "chord"):
    idx = jnp.asarray(window_index(data.drive, data.step, context_frames, max_offset))
    if idx.shape[0] == 0:
        raise ValueError("no complete windows in the data (drives too short?)")
    lat = jnp.asarray(latents)
    poses = jnp.asarray(data.poses)
    fn = jax.jit(sample_wm_batch, static_argnums=(4, 5, 6, 7))
    while True:
        key, k = jax.random.split(key)
        yield fn(k, lat, poses, idx, batch_size, context_frames, max_offset, yaw_mode)


# ----------------------------------------------------------------------------- latents


@functools.lru_cache(maxsize=None)
def _encoder(vae_cfg_unscaled, devices: tuple):
    from vanderer_jax import distributed
    from vanderer_jax.nets import vae as vae_net

    return distributed.batch_parallel(lambda p, x: vae_net.vae_encode(p, vae_cfg_unscaled, x), 1, 1, devices)


def encode_latents(vae_params, vae_cfg, frames, chunk: int = 256, progress: bool = False,
                   desc: str = "encode", devices=None) -> np.ndarray:
    """Encode all frames once with the frozen VAE -> (N, h, w, c) float32 latents scaled by
    `vae_cfg.scale_factor` (exactly `vae_encode(params, vae_cfg, frames)`).

    Fixed-size chunks (the last one padded) and one jitted encoder per unscaled config and device
    set, so one compile serves every call. Each chunk is split over `devices` (default: this
    process's local devices; `distributed.batch_parallel`), so a CPU process started with one
    forced device per core encodes on all of them. `progress`: a tqdm bar over the frames (tens
    of thousands of frames take tens of minutes on a CPU)."""
    from vanderer_jax import distributed

    frames = np.asarray(frames)
    n = frames.shape[0]
    if n == 0:
        return np.zeros((0,) + tuple(vae_cfg.latent_shape), np.float32)
    enc, n_dev = _encoder(dataclasses.replace(vae_cfg, scale_factor=1.0),
                          tuple(jax.local_devices() if devices is None else devices))
    chunk = distributed.round_up(max(1, min(chunk, n)), n_dev)
    out = []
    from tqdm.auto import tqdm

    with tqdm(total=n, disable=not progress, desc=desc, unit="frame", mininterval=10.0) as bar:
        for s in range(0, n, chunk):
            x = frames[s:s + chunk]
            pad = chunk - x.shape[0]
            if pad:
                x = np.concatenate([x, np.zeros((pad,) + x.shape[1:], x.dtype)])
            out.append(np.asarray(enc(vae_params, x))[: chunk - pad])
            bar.update(chunk - pad)
    z = np.concatenate(out).astype(np.float32)
    return z * np.float32(vae_cfg.scale_factor) if vae_cfg.scale_factor != 1.0 else z


def latent_std(vae_params, vae_cfg, frames, max_frames: int = 20000, seed: int = 0, chunk: int = 256) -> float:
    """Std of the unscaled latents over (a subsample of) the frames: the scale factor is 1 / std."""
    frames = np.asarray(frames)
    if frames.shape[0] > max_frames:
        sel = np.random.default_rng(seed).choice(frames.shape[0], max_frames, replace=False)
        frames = frames[np.sort(sel)]
    z = encode_latents(vae_params, dataclasses.replace(vae_cfg, scale_factor=1.0), frames, chunk=chunk)
    return float(np.std(z.astype(np.float64)))


# ----------------------------------------------------------------------------- synthetic


def synthetic_drives(n_drives: int, steps: int, image_size: int, seed: int = 0, speed: float = 5.0):
    """Smooth random drives (poses 1 policy call apart at `speed` m/call) with frames that depend
    smoothly on the pose: for tests and smoke runs of the training code, not for real training."""
    rng = np.random.default_rng(seed)
    s = image_size
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    frames, poses, drive, step = [], [], [], []
    for d in range(n_drives):
        yaw = np.cumsum(rng.normal(0.0, 0.08, steps)) + rng.uniform(-np.pi, np.pi)
        x = np.cumsum(speed * np.cos(yaw)) + rng.uniform(0, 200)
        y = np.cumsum(speed * np.sin(yaw)) + rng.uniform(0, 200)
        p = np.stack([x, y, yaw], -1).astype(np.float32)
        ph = (p[:, :1, None] * 0.05 + p[:, 1:2, None] * 0.03)
        r = 0.5 + 0.5 * np.sin(2 * np.pi * (xx[None] + ph) + p[:, 2, None, None])
        g = 0.5 + 0.5 * np.cos(2 * np.pi * (yy[None] * 1.5 - ph))
        b = np.broadcast_to((yy[None] > 0.5).astype(np.float32), r.shape)
        img = np.stack([r, g, b * 0.6 + 0.2], -1)
        frames.append((img * 255).astype(np.uint8))
        poses.append(p)
        drive.append(np.full((steps,), d, np.int32))
        step.append(np.arange(steps, dtype=np.int32))
    return (np.concatenate(frames), np.concatenate(poses), np.concatenate(drive), np.concatenate(step))


def write_synthetic(data_dir: str, towns: list[str], drives_per_town: int, steps: int, image_size: int,
                    seed: int = 0, all_towns: list[str] | None = None) -> dict:
    """A data directory of synthetic drives (one shard per town) with a valid manifest."""
    all_towns = list(all_towns or towns)
    m = new_manifest(image_size, all_towns, {"synthetic": True}, {"synthetic": True})
    for t in towns:
        tid = all_towns.index(t)
        fr, po, dr, st = synthetic_drives(drives_per_town, steps, image_size, seed + 101 * tid)
        m = add_shard(m, write_shard(data_dir, t, 0, tid, fr, po, dr, st))
    write_manifest(data_dir, m)
    return m
