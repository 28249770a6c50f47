"""The discrete-time CBF shield (paper Section IV-C) as a TorchRL transform.

- `CBFShield` (`transform`) -- the transform: keys, specs, the inverse pass, the penalty.
- `ShieldSpec` (`spec`) -- the shield's options for the coverage env, validated;
  `shielded_env(env, spec)` -- the env behind that shield (`CBFShield.from_spec`).
- its stages, in order: `build` (nominal check and QP rows), `solve` (the backend's
  strategy, else constraint generation), `certify` (exact check, outputs);
  `presets` -- the paper's barriers from an env's config (`CBFShield.for_env`).
- `DoubleIntegrator` -- the prediction model (eq. 4, 13); `Disturbance` -- a bounded
  model error the shield can be made robust to.
- `constraints` -- the constraint builders.
- `certificate` -- the exact check and the line search.
- `qp` -- the batched QP types every backend shares; `backends` -- the QP backends.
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
from safe_coverage.shield.disturbance import Disturbance
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.qp import NoSolutionFound, QPProblem, QPSolution, QPStatus
from safe_coverage.shield.spec import ShieldSpec, shielded_env
from safe_coverage.shield.transform import MODES, CBFShield, ShieldOutput

__all__ = [
    "CBFShield",
    "ShieldOutput",
    "ShieldSpec",
    "shielded_env",
    "MODES",
    "DoubleIntegrator",
    "Disturbance",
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
