"""Learning algorithms composed from TorchRL's multi-agent modules and losses.

One module per algorithm; each registers its class with
[`register_algorithm`][safe_coverage.algorithms.register_algorithm] into `ALGORITHMS`, the
package's one registry pattern (`safe_coverage._registry`, shared with the QP backends and
the controllers). Every module of this package is imported here, so a new algorithm is one
new file.
"""

from __future__ import annotations

import importlib
import pkgutil

from .base import (
    ALGORITHMS,
    Algorithm,
    AlgorithmParts,
    algorithm_names,
    get_algorithm,
    register_algorithm,
)
from .iql import IQL
from .maddpg import MADDPG
from .marlsp import MARLSP
from .ppo import IPPO, MAPPO

for _module in pkgutil.iter_modules(__path__):
    importlib.import_module(f"{__name__}.{_module.name}")

__all__ = [
    "ALGORITHMS",
    "IPPO",
    "IQL",
    "MADDPG",
    "MAPPO",
    "MARLSP",
    "Algorithm",
    "AlgorithmParts",
    "algorithm_names",
    "get_algorithm",
    "register_algorithm",
]
