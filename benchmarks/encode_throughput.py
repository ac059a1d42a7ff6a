"""Frames per second of `dataset.encode_latents` (the shipped VAE) on 1, 2, ... forced CPU devices.

    python benchmarks/encode_throughput.py                       # 1 and one device per core
    python benchmarks/encode_throughput.py --devices 1,2,4 --frames 1024

Encoding a data set is the long host-side stage of a CPU retrain (`scripts/cpu_train.py`: ~95,000
frames). One XLA CPU device runs a batch of the VAE's convolutions on about one core; with one
forced device per core `encode_latents` splits each chunk over them
(`distributed.batch_parallel`). Each device count runs in its own subprocess
(`XLA_FLAGS=--xla_force_host_platform_device_count=N` must be set before jax is imported):
compile (the first chunk) timed apart, then `--frames` random frames in chunks of `--chunk`.
Writes benchmarks/results/encode_throughput_<host>.json with the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

CHILD = """
import dataclasses, json, sys, time
import jax, numpy as np
from vanderer_jax import pretrained, weights as W
from vanderer_jax.config import get_preset
from vanderer_jax.data import dataset as ds
frames_n, chunk = int(sys.argv[1]), int(sys.argv[2])
preset = get_preset("cpu")
vae, man = W.load_weights("vae", pretrained.param_templates(preset, "random").vae)
vae = jax.tree.map(lambda x: x.astype(np.float32) if x.dtype == np.float16 else x, vae)
cfg = dataclasses.replace(preset.vae, scale_factor=float(man["scale_factor"]))
s = preset.env.image_size
x = np.random.default_rng(0).integers(0, 255, (frames_n, s, s, 3), dtype=np.uint8)
t = time.perf_counter(); ds.encode_latents(vae, cfg, x[:chunk], chunk=chunk); compile_s = time.perf_counter() - t
t = time.perf_counter(); ds.encode_latents(vae, cfg, x, chunk=chunk); run_s = time.perf_counter() - t
print(json.dumps({"devices": jax.device_count(), "compile_s": round(compile_s, 2), "run_s": round(run_s, 2),
                  "frames_per_s": round(frames_n / run_s, 1)}))
"""


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--devices", default=None, help="forced CPU device counts, e.g. 1,2 (default: 1 and one per core)")
    p.add_argument("--frames", type=int, default=768)
    p.add_argument("--chunk", type=int, default=128)
    p.add_argument("--out", default=None)
    args = p.parse_args(argv)
    cores = os.cpu_count() or 1
    counts = [int(c) for c in args.devices.split(",")] if args.devices else sorted({1, cores})
    if any(c < 1 for c in counts) or args.frames < args.chunk or args.chunk < 1:
        p.error("device counts must be >= 1 and --frames >= --chunk >= 1")
    sys.path.insert(0, ROOT)
    from vanderer_jax.machine import machine_name

    rows = []
    for n in counts:
        env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
                   XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count={n}".strip())
        r = subprocess.run([sys.executable, "-c", CHILD, str(args.frames), str(args.chunk)], env=env,
                           capture_output=True, text=True)
        if r.returncode:
            print(r.stderr[-2000:], file=sys.stderr)
            return r.returncode
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(f"{n} device(s): {rows[-1]['frames_per_s']} frames/s (compile {rows[-1]['compile_s']} s)", flush=True)
    out = args.out or os.path.join(ROOT, "benchmarks", "results", f"encode_throughput_{socket.gethostname()}.json")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        json.dump({"machine": machine_name(), "cores": cores, "frames": args.frames, "chunk": args.chunk,
                   "rows": rows}, f, indent=1)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
