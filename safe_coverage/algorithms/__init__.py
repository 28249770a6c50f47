"""Learning algorithms composed from TorchRL's multi-agent modules and losses."""

from __future__ import annotations

from .iql import IQL
from .maddpg import MADDPG, AlgorithmParts
from .marlsp import MARLSP

__all__ = ["IQL", "MADDPG", "MARLSP", "AlgorithmParts", "ALGORITHMS", "get_algorithm"]

ALGORITHMS = {cls.name: cls for cls in (MARLSP, MADDPG, IQL)}


def get_algorithm(name: str):
    """The algorithm class registered as ``name``."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; available: {sorted(ALGORITHMS)}")
    return ALGORITHMS[name]
