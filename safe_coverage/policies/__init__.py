"""Non-learned controllers, and one registry of them by name.

Every controller is a TensorDict module that reads the env's true-state keys and writes
`("agents", "action")`. `make_controller` builds one by name with its weights as
keyword arguments; the names are what `safe-coverage rollout --policy` and
`safe-coverage evaluate --algos` accept (`NAME+shield` runs it behind the shield).
"""

from __future__ import annotations

import inspect
from typing import Any

from tensordict.nn import TensorDictModuleBase

from ..envs.config import CoverageConfig
from .assignment import AssignmentPolicy, GreedyAssignmentPolicy, HungarianAssignmentPolicy
from .gradient import GradientCoveragePolicy
from .lookahead import LookaheadPlanner, default_candidates, make_candidates

__all__ = [
    "CONTROLLERS",
    "AssignmentPolicy",
    "GradientCoveragePolicy",
    "GreedyAssignmentPolicy",
    "HungarianAssignmentPolicy",
    "LookaheadPlanner",
    "controller_names",
    "default_candidates",
    "make_candidates",
    "make_controller",
]

CONTROLLERS: dict[str, type[TensorDictModuleBase]] = {
    "gradient": GradientCoveragePolicy,
    "greedy": GreedyAssignmentPolicy,
    "hungarian": HungarianAssignmentPolicy,
    "lookahead": LookaheadPlanner,
}
"""Registered controllers by name (add one with `CONTROLLERS[name] = cls`)."""


def controller_names() -> list[str]:
    """The registered controller names, sorted."""
    return sorted(CONTROLLERS)


def make_controller(name: str, config: CoverageConfig, **options: Any) -> TensorDictModuleBase:
    """The controller registered as `name` for `config`, with keyword `options`.

    Options a controller does not take are dropped only if they are `shield_options`
    (which only the lookahead planner uses, for its simulation env); any other unknown
    option is an error naming the accepted ones.

    Raises:
        ValueError: an unknown name (the message lists the registered ones) or option.
    """
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; available: {controller_names()}")
    cls = CONTROLLERS[name]
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "config")]
    opts = dict(options)
    if "shield_options" not in accepted:
        opts.pop("shield_options", None)
    unknown = sorted(set(opts) - set(accepted))
    if unknown:
        raise ValueError(f"controller {name!r}: unknown option(s) {unknown}; accepted: {sorted(accepted)}")
    return cls(config, **opts)
