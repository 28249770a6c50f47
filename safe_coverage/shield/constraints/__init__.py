"""Constraint builders of the CBF shield: one module per barrier family.

Each builder turns the step's `ShieldState` into linear QP rows
(`ConstraintBuilder.linearize`, at the stop action) and evaluates its exact
discrete-time CBF condition (`ConstraintBuilder.margin`). See
`safe_coverage.shield.constraints.base` for how to write a new one.
"""

from __future__ import annotations

from .base import ConstraintBuilder, PairIndex, Rows, ShieldState, check_eta, first_crossing
from .boundary import BoundaryBuilder
from .collision import CollisionBuilder
from .connectivity import (
    ConnectivityBuilder,
    critical_edges,
    critical_pairs,
    graph_connected,
    spanning_tree_edges,
)
from .input_bound import InputBound
from .obstacle import ObstacleBuilder
from .velocity import VelocityLimit

__all__ = [
    "ConstraintBuilder",
    "Rows",
    "ShieldState",
    "PairIndex",
    "check_eta",
    "first_crossing",
    "CollisionBuilder",
    "ObstacleBuilder",
    "ConnectivityBuilder",
    "VelocityLimit",
    "InputBound",
    "BoundaryBuilder",
    "critical_edges",
    "spanning_tree_edges",
    "critical_pairs",
    "graph_connected",
]
