"""Acceleration bound $\\|u_i\\| \\le u_{max}$.

$$
m(u) = \\max(u_{max}^2, \\|u_{stop,i}\\|^2) - \\|u_i\\|^2 \\ge 0 .
$$

A plain bound (no rate eta). The stop action is always admitted (Remark 4): with
`u_max >= v_max / dt` (validated by `DoubleIntegrator`) the max only matters
for a speed above `v_max` by rounding. The QP uses the inscribed regular polygon
with one vertex along the stop action, so the stop action stays QP-feasible even when
it lies on the disc; the certificate checks the exact disc.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._polygon import POLYGON_SHRINK, check_sides, polygon_normals, rotate_to
from .base import ConstraintBuilder, Rows, ShieldState, check_positive, dot, sqnorm

__all__ = ["InputBound"]


class InputBound(ConstraintBuilder):
    """Keeps $\\|u_i\\| \\le u_{max}$ for every agent.

    Args:
        u_max: acceleration bound [m/s^2].

    Keyword Args:
        sides: rows of the inscribed polygon in the QP (>= 3).

    Examples:
        >>> InputBound(2.0).sides
        8
    """

    name = "input"
    coupling = "agent"
    uses_eta = False
    disturbed = "none"

    def __init__(self, u_max: float, *, sides: int = 8):
        super().__init__()
        self.u_max = check_positive("InputBound", "u_max", u_max)
        self.sides = check_sides("InputBound", sides)
        self.register_buffer("normals", polygon_normals(self.sides))

    def _radius2(self, state: ShieldState) -> Tensor:
        """`max(u_max^2, ||u_stop||^2)`, `[B, N]`."""
        return sqnorm(state.u_stop).clamp_min(self.u_max**2)

    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            g = rotate_to(self.normals.to(state.xi), state.u_stop)  # [B, N, M, 2]
            radius = self._radius2(state).sqrt() * (POLYGON_SHRINK * math.cos(math.pi / self.sides))
            h = radius.unsqueeze(-1) - dot(g, state.u_stop.unsqueeze(-2))
            ones = torch.ones_like(h, dtype=torch.bool)
            return Rows(g=g, h=h, mask=ones, coupling="agent", norm=1.0)

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    def reach(self, state: ShieldState) -> Tensor:
        """The polygon is inscribed in `||u|| <= r`: `||u - u_stop|| <= r + ||u_stop||`."""
        s2 = sqnorm(state.u_stop)
        return s2.clamp_min(self.u_max**2).sqrt() + s2.sqrt()

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        return (self._radius2(state) - sqnorm(u)).unsqueeze(-1)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        s2 = sqnorm(state.u_stop)
        a = -sqnorm(direction)
        b = -2.0 * dot(state.u_stop, direction)
        c = s2.clamp_min(self.u_max**2) - s2
        return a.unsqueeze(-1), b.unsqueeze(-1), c.unsqueeze(-1)

    def extra_repr(self) -> str:
        return f"u_max={self.u_max}, sides={self.sides}"
