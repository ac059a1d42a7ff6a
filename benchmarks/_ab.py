"""Shared by the A/B benchmarks: interleaved timing and paired ratios."""

from __future__ import annotations

import time

import numpy as np


def interleaved_ms(calls: dict, rounds: int) -> dict[str, list[float]]:
    """Wall milliseconds of each blocking zero-argument call, `rounds` times, in one process with
    the order flipped every round, so that load drift hits every variant alike."""
    names = list(calls)
    wall = {n: [] for n in names}
    for r in range(rounds):
        for n in (names if r % 2 == 0 else names[::-1]):
            t0 = time.perf_counter()
            calls[n]()
            wall[n].append(1e3 * (time.perf_counter() - t0))
    return wall


def paired_summary(wall: dict, ref) -> dict:
    """Per variant: median and p90 (ms), and the median over rounds of its time / `ref`'s."""
    r = np.asarray(wall[ref])
    return {n: {"median_ms": float(np.median(t)), "p90_ms": float(np.percentile(t, 90)),
                "paired_ratio": float(np.median(np.asarray(t) / r))} for n, t in wall.items()}


def warm_step(compiled, args):
    """(compiled, args as a list) after one call: the memory (args[2]) is the call's output, as in
    a drive, so the timed calls see a database that has been written to."""
    import jax

    args = list(args)
    out = compiled(*args)
    jax.block_until_ready(out)
    args[2] = out[1]
    return compiled, args


def interleaved_steps(variants: dict, rounds: int):
    """Time compiled guided steps {name: (compiled, args)} interleaved (`interleaved_ms`), each
    call threading its memory into the next. Returns (wall ms per name, CPU seconds the VM's host
    stole meanwhile, or None where /proc/stat has no steal)."""
    import jax

    from vanderer_jax.machine import cpu_steal_s

    def call(name):
        c, args = variants[name]

        def run():
            out = c(*args)
            jax.block_until_ready(out)
            args[2] = out[1]  # the memory carries on, as in a drive
        return run

    steal0 = cpu_steal_s()
    times = interleaved_ms({n: call(n) for n in variants}, rounds)
    return times, (None if steal0 is None else cpu_steal_s() - steal0)


def report(title: str, times: dict, ref, steal, out: str | None, args: dict, label=str) -> dict:
    """Print each variant's median, p90 and paired ratio against `ref` (and the steal); write the
    JSON to `out` if given. Returns `paired_summary`'s dict."""
    import json

    from vanderer_jax.machine import machine_name

    res = paired_summary(times, ref)
    print(f"device {machine_name()}, {title}")
    for n in times:
        print(f"  {label(n):<50} median {res[n]['median_ms']:7.1f} ms  p90 {res[n]['p90_ms']:7.1f}  "
              f"paired ratio vs {label(ref)}: {res[n]['paired_ratio']:.3f}")
    if steal is not None:
        print(f"  CPU time stolen by the VM's host: {steal:.1f} s")
    if out:
        with open(out, "w") as f:
            json.dump({"machine": machine_name(), "args": args, "results": res, "times_ms": times,
                       "cpu_steal_s": steal}, f)
        print(f"wrote {out}")
    return res
