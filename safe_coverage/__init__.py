"""safe-coverage: safe multi-agent RL for multi-UAV dynamic coverage on TorchRL.

Public API:

- `CoverageEnv`, `CoverageConfig`, `make_config` -- the coverage task.
- `CBFShield`, `DoubleIntegrator` -- the discrete-time CBF shield transform;
  `ShieldSpec`, `shielded_env` -- its options for the coverage env and the shielded env.
- `GradientCoveragePolicy` -- the gradient baseline (eq. 28).
"""

from __future__ import annotations

from .envs import CoverageConfig, CoverageEnv, make_config
from .policies import GradientCoveragePolicy
from .shield import CBFShield, DoubleIntegrator, ShieldSpec, shielded_env

__version__ = "0.1.0"

__all__ = [
    "CBFShield",
    "CoverageConfig",
    "CoverageEnv",
    "DoubleIntegrator",
    "GradientCoveragePolicy",
    "ShieldSpec",
    "make_config",
    "shielded_env",
]
