"""vanderer-jax: VANDERER (curiosity-guided diffusion policy for map-free exploration) in pure JAX.

Modules (see DESIGN.md): `ddpm`, `matching`, `cem` (pure kernels); `nets` (flax modules);
`policy`, `world_model`, `guidance` (composition); `env` (MJX town); `data`, `train`.
"""

from vanderer_jax import config
from vanderer_jax.config import (
    EnvConfig,
    GuidanceConfig,
    NoMaDConfig,
    PolicyConfig,
    Preset,
    VAEConfig,
    WorldModelConfig,
    get_preset,
)

__version__ = "0.1.0"

__all__ = [
    "config",
    "EnvConfig",
    "GuidanceConfig",
    "NoMaDConfig",
    "PolicyConfig",
    "Preset",
    "VAEConfig",
    "WorldModelConfig",
    "get_preset",
]
