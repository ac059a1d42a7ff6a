"""A/B of the matching's tile size (pair_batch) inside the whole guided step, cpu preset, one
process, calls interleaved (order flipped every round) so load drift hits every variant alike.

    python benchmarks/pair_batch_step_ab.py --pair-batches 4,16 --rounds 10

`novelty`'s default tile is `matching.default_pair_batch`, from `matching.CPU_PAIR_BATCH_BYTES`
(1 MiB = 4 pairs of 16x16 patches); each variant is compiled with that budget set to its size.
Random nets of the preset's sizes, full database (as `guidance_latency.py`).
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import guidance_latency as gl  # noqa: E402
from _ab import interleaved_steps, report, warm_step  # noqa: E402
from vanderer_jax import matching  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--pair-batches", default="4,16")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--preset", default="cpu")
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    pbs = [int(x) for x in a.pair_batches.split(",") if x]
    cfg = get_preset(a.preset).replace(guidance={"strategy": "vanderer", "variance_threshold": 0.0})
    params = gl.random_params_cached(cfg, "vanderer", None)
    lat = cfg.vae.latent_shape
    per_pair = 4 * (lat[0] * lat[1]) ** 2
    saved = matching.CPU_PAIR_BATCH_BYTES
    variants = {}
    try:
        for b in pbs:
            matching.CPU_PAIR_BATCH_BYTES = b * per_pair  # read when the step is traced
            c, args, comp, _ = gl.compile_step(params, cfg, 1)
            variants[b] = warm_step(c, args)
            print(f"pair_batch={b}: compiled in {comp:.1f} s", flush=True)
    finally:
        matching.CPU_PAIR_BATCH_BYTES = saved

    times, steal = interleaved_steps(variants, a.rounds)
    report(f"preset {a.preset}, guided step, {a.rounds} rounds", times, pbs[0], steal, a.out, vars(a),
           label=lambda b: f"pair_batch={b}")

if __name__ == "__main__":
    main()
