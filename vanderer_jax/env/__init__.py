"""The MJX town environment: towns, MJCF, renderer, PID controller, coverage metrics, brax Env.

Public API (re-exported lazily, so `from vanderer_jax.env import towns` stays light and does not
import brax or MJX):

- `VandererEnv(town | [towns], cfg, horizon=8)`, `make_env(town, cfg)`, `EnvCore`, `TownTables`
  (env.py): reset / reset_at / step, in_collision, render_pose.
- `get_town`, `TOWN_NAMES`, `Town` (towns.py).
- `PIDParams`, `PIDState`, `pid_control`, `robot_to_world`, `world_to_robot` (controller.py).
- `CoverageState`, `init_coverage`, `update_coverage`, `area_m2`, `apl`, `pf_percent`,
  `contact_percent` (coverage.py).
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "VandererEnv": "env", "make_env": "env", "EnvCore": "env", "TownTables": "env",
    "footprint_overlap": "env",
    "get_town": "towns", "TOWN_NAMES": "towns", "Town": "towns",
    "PIDParams": "controller", "PIDState": "controller", "pid_control": "controller",
    "init_pid_state": "controller", "robot_to_world": "controller", "world_to_robot": "controller",
    "CoverageState": "coverage", "init_coverage": "coverage", "update_coverage": "coverage",
    "area_m2": "coverage", "apl": "coverage", "pf_percent": "coverage",
    "contact_percent": "coverage",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'vanderer_jax.env' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"vanderer_jax.env.{mod}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
