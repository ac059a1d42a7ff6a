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
