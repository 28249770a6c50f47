"""Non-learned controllers, and one registry of them by name.

Every controller is a TensorDict module that reads the env's true-state keys and writes
`("agents", "action")`. `make_controller` builds one by name with its weights as
keyword arguments; the names are what `safe-coverage rollout --policy` and
`safe-coverage evaluate --algos` accept (`NAME+shield` runs it behind the shield;
`safe_coverage.policies.factory` builds both for a scenario). The lookahead planner's
candidate rules are named by the grammar of `safe_coverage.policies.candidates`.
`CostAssignmentPolicy` is the assignment rule with a weighted cost, whose weights the `cem`
algorithm learns (`safe_coverage.algorithms.cem`); it is not in the registry.
"""

from __future__ import annotations

from .assignment import AssignmentPolicy, GreedyAssignmentPolicy, HungarianAssignmentPolicy
from .candidates import default_candidates, make_candidates
from .cost_assignment import CostAssignmentPolicy
from .gradient import GradientCoveragePolicy
from .lookahead import LookaheadPlanner
from .registry import CONTROLLERS, controller_names, make_controller

__all__ = [
    "CONTROLLERS",
    "AssignmentPolicy",
    "CostAssignmentPolicy",
    "GradientCoveragePolicy",
    "GreedyAssignmentPolicy",
    "HungarianAssignmentPolicy",
    "LookaheadPlanner",
    "controller_names",
    "default_candidates",
    "make_candidates",
    "make_controller",
]

CONTROLLERS.update({
    "gradient": GradientCoveragePolicy,
    "greedy": GreedyAssignmentPolicy,
    "hungarian": HungarianAssignmentPolicy,
    "lookahead": LookaheadPlanner,
})
