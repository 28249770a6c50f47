"""The multi-UAV dynamic coverage task (Section III of the paper)."""

from __future__ import annotations

from .config import SCENARIOS, ConfigError, CoverageConfig, make_config, scenario_names
from .coverage_env import CoverageEnv
from .discrete import DiscreteActions
from .observation import ObservationLayout

__all__ = [
    "SCENARIOS",
    "ConfigError",
    "CoverageConfig",
    "CoverageEnv",
    "DiscreteActions",
    "ObservationLayout",
    "make_config",
    "scenario_names",
]
