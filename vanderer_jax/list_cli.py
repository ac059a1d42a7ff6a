"""`vanderer list`: the towns, the methods (with their aliases), the presets and which presets
ship trained weights. Reads the weight manifests only; imports no JAX.

    vanderer list
"""

from __future__ import annotations

import argparse

LAZY_JAX = True  # cli.main: nothing here needs JAX (nor its compilation cache)

# One line per town (towns.SPECS; the module docstring of vanderer_jax/env/towns.py has more).
TOWN_HELP = {
    "town01": "a small town of T-junctions: an outer rectangle, streets that end on other streets",
    "town02": "smaller and compact: short blocks, narrow gaps, low houses packed together",
    "town03": "a large irregular city: jittered grid, two diagonals, a wide avenue, a one-way roundabout",
    "town04": "a small town inside a long two-lane loop road with rounded corners",
    "town05": "a square grid of wide multi-lane roads, taller buildings",
}

# One line per preset (config.PRESETS).
PRESET_HELP = {
    "paper": "the paper's sizes (N = 32, L = 2), meant for a GPU",
    "cpu": "small nets, real-time guidance on a 2-core CPU",
    "cpu_fast": "the cpu nets with a cheaper world-model rollout and database: about half the step",
    "tiny": "everything tiny, for tests (compiles in seconds)",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    pass


def _table(rows, indent: str = "  ") -> str:
    width = max(len(r[0]) for r in rows)
    return "\n".join(f"{indent}{a:<{width}}  {b}" for a, b in rows)


def run(args: argparse.Namespace) -> int:
    from vanderer_jax import strategies
    from vanderer_jax.config import PRESETS
    from vanderer_jax.env import towns
    from vanderer_jax.explore_cli import shipped_presets

    rows = [(name, f"{towns.SPECS[name]().extent:g} m square; {TOWN_HELP.get(name, '')}") for name in towns.TOWN_NAMES]
    print("towns (--town):\n" + _table(rows))

    rows = [(s.name, s.help + (f" (alias: {', '.join(s.aliases)})" if s.aliases else ""))
            for s in strategies.REGISTRY.values()]
    print("\nmethods (--method):\n" + _table(rows))

    shipped = shipped_presets()
    rows = []
    for name in PRESETS:
        if name in shipped:
            w = "weights ship" + (f" (the {shipped[name]} preset's)" if shipped[name] != name else "")
        else:
            w = f"no weights ship (train: bash scripts/device_train.sh --preset {name}; or --random-init)"
        rows.append((name, f"{PRESET_HELP.get(name, '')}; {w}"))
    print("\npresets (--preset):\n" + _table(rows))
    return 0
