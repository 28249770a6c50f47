"""The discrete-time CBF shield (paper Section IV-C) as a TorchRL transform.

- :class:`CBFShield` -- the transform (joint or decentralized QP + exact certificate).
- :class:`DoubleIntegrator` -- the prediction model (eq. 4, 13).
- :mod:`~safe_coverage.shield.constraints` -- the constraint builders.
- :mod:`~safe_coverage.shield.certificate` -- the exact check and the line search.
- :mod:`~safe_coverage.shield.qp` -- the batched QP types every backend shares.
"""

from __future__ import annotations

from safe_coverage.shield.constraints import (
    BoundaryBuilder,
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    InputBound,
    ObstacleBuilder,
    Rows,
    ShieldState,
    VelocityLimit,
)
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.qp import NoSolutionFound, QPProblem, QPSolution, QPStatus
from safe_coverage.shield.transform import MODES, CBFShield, ShieldOutput

__all__ = [
    "CBFShield",
    "ShieldOutput",
    "MODES",
    "DoubleIntegrator",
    "ConstraintBuilder",
    "Rows",
    "ShieldState",
    "CollisionBuilder",
    "ObstacleBuilder",
    "ConnectivityBuilder",
    "VelocityLimit",
    "InputBound",
    "BoundaryBuilder",
    "QPProblem",
    "QPSolution",
    "QPStatus",
    "NoSolutionFound",
]
