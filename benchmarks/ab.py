"""A/B of whole guided steps under different configs (presets, or a preset with overrides), one
process, calls interleaved (order flipped every round) so load drift hits every variant alike.

    python benchmarks/ab.py --variants "cpu;cpu_fast;cpu_fast:world_model.sample_steps=1"

A variant is PRESET[:SECTION.FIELD=VALUE,...] (values parsed as Python literals). Random nets of
the first variant's sizes, shared by every variant (only inference-time knobs may differ), full
database, the newest-frame path (as `guidance_latency.py`). Prints median, p90 and the median over
rounds of each variant's time over the first's.
"""

from __future__ import annotations

import argparse
import ast
import os
import sys

sys.path.insert(0, os.path.dirname(__file__))
sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import guidance_latency as gl  # noqa: E402
from _ab import interleaved_steps, report, warm_step  # noqa: E402
from vanderer_jax.config import get_preset  # noqa: E402


def parse_variant(spec: str):
    """'PRESET[:sec.field=val,...]' -> the validated Preset (strategy vanderer, always guided)."""
    name, _, rest = spec.partition(":")
    cfg = get_preset(name.strip())
    sections: dict[str, dict] = {}
    for item in filter(None, (x.strip() for x in rest.split(","))):
        key, eq, val = item.partition("=")
        sec, dot, field = key.partition(".")
        if not (eq and dot):
            raise SystemExit(f"bad override {item!r} in {spec!r}: want SECTION.FIELD=VALUE")
        try:
            value = ast.literal_eval(val)
        except (ValueError, SyntaxError):
            value = val
        sections.setdefault(sec, {})[field] = value
    sections.setdefault("guidance", {}).update(strategy="vanderer", variance_threshold=0.0)
    return cfg.replace(**sections)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", default="cpu;cpu_fast", help="';'-separated PRESET[:SEC.FIELD=VAL,...]")
    p.add_argument("--rounds", type=int, default=10)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    specs = [s.strip() for s in a.variants.split(";") if s.strip()]
    cfgs = {s: parse_variant(s) for s in specs}
    params = gl.random_params_cached(cfgs[specs[0]], "vanderer", None)
    variants = {}
    for s, cfg in cfgs.items():
        c, args, comp, flops = gl.compile_step(params, cfg, 1)
        variants[s] = warm_step(c, args)
        print(f"{s}: compiled in {comp:.1f} s, {flops / 1e9:.2f} GFLOP (XLA)", flush=True)

    times, steal = interleaved_steps(variants, a.rounds)
    report(f"guided step, batch 1, {a.rounds} rounds", times, specs[0], steal, a.out, vars(a))


if __name__ == "__main__":
    main()
