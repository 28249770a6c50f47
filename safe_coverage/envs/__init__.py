"""The multi-UAV dynamic coverage task (Section III of the paper)."""

from __future__ import annotations

from .config import (
    SCENARIOS,
    SPAWN_LAYOUTS,
    SWARM_SCENARIOS,
    ConfigError,
    CoverageConfig,
    make_config,
    scenario_names,
    swarm_config,
    swarm_scenario_names,
)
from .coverage_env import CoverageEnv
from .discrete import DiscreteActions
from .observation import LocalObservationLayout, ObservationLayout, observation_layout

__all__ = [
    "SCENARIOS",
    "SPAWN_LAYOUTS",
    "SWARM_SCENARIOS",
    "ConfigError",
    "CoverageConfig",
    "CoverageEnv",
    "DiscreteActions",
    "LocalObservationLayout",
    "ObservationLayout",
    "make_config",
    "observation_layout",
    "scenario_names",
    "swarm_config",
    "swarm_scenario_names",
]
