"""What machine and code a figure was measured on (printed with every benchmark and stored with
every run)."""

from __future__ import annotations

import os
import platform
import subprocess


def cpu_name() -> str:
    """The CPU's model name from /proc/cpuinfo (falls back to platform's answer)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine() or "unknown cpu"


def machine_name() -> str:
    """`<jax platform>:<device kind> / <cpu> x<cores>`."""
    import jax

    dev = jax.devices()[0]
    return f"{dev.platform}:{getattr(dev, 'device_kind', dev.platform)} / {cpu_name()} x{os.cpu_count()}"


def cpu_steal_s(stat_path: str = "/proc/stat") -> float | None:
    """CPU time the hypervisor has taken from this VM since boot, summed over cores (the `steal`
    field of /proc/stat), in seconds; None where the kernel does not report it. Benchmarks print
    the steal during a run: a shared VM's host can take tens of seconds of CPU from a
    one-minute benchmark, which slows every part alike: one two-minute guided-step benchmark on
    the 2-core Intel Xeon VM lost 41 s to steal and its median doubled (docs/performance.md)."""
    try:
        with open(stat_path) as f:
            fields = f.readline().split()
        if fields[0] != "cpu" or len(fields) < 9:
            return None
        return int(fields[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def git_commit() -> str:
    """The checkout's HEAD commit ("unknown" outside a git checkout)."""
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                              timeout=5).stdout.strip() or "unknown"
    except Exception:
        return "unknown"
