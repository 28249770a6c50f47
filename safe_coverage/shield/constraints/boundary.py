"""Keep-inside-the-area barrier (optional; not in the paper).

For the box $[lo + \\mu, hi - \\mu]^2$ (margin $\\mu$), four linear barriers
per agent, e.g. $h(\\xi_i) = (hi_x - \\mu) - \\xi_{i,x}$, with
$h(\\xi_{k+1}) \\ge (1 - \\eta) h(\\xi_k)$. Linear in `u`, so the QP rows are exact.
Since $x_{k+1} = \\xi_k$, the true positions stay in the box too.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import ConstraintBuilder, Rows, ShieldState, check_positive

__all__ = ["BoundaryBuilder"]

_NORMALS = ((1.0, 0.0), (-1.0, 0.0), (0.0, 1.0), (0.0, -1.0))


class BoundaryBuilder(ConstraintBuilder):
    """Keeps every $\\xi_i$ inside an axis-aligned box.

    Args:
        low: `(x, y)` lower corner [m].
        high: `(x, y)` upper corner [m].

    Keyword Args:
        margin: distance kept from the walls [m].
        eta: the CBF rate in (0, 1].

    Examples:
        >>> BoundaryBuilder((0.0, 0.0), (20.0, 20.0), margin=0.2).bounds
        tensor([19.8000, -0.2000, 19.8000, -0.2000], dtype=torch.float64)
    """

    name = "boundary"
    coupling = "agent"
    convex = True
    disturbed = "agent"

    def __init__(
        self,
        low: tuple[float, float],
        high: tuple[float, float],
        *,
        margin: float = 0.0,
        eta: float = 0.5,
    ):
        super().__init__(eta=eta)
        if len(low) != 2 or len(high) != 2:
            raise ValueError(
                f"BoundaryBuilder.low/high must be pairs (x, y), got {low!r}, {high!r}"
            )
        lo, hi = [float(v) for v in low], [float(v) for v in high]
        if not all(math.isfinite(v) for v in lo + hi):
            raise ValueError(f"BoundaryBuilder.low/high must be finite, got {low!r}, {high!r}")
        self.margin_m = check_positive("BoundaryBuilder", "margin", margin, allow_zero=True)
        for k in range(2):
            if not math.isfinite(hi[k]) or hi[k] - lo[k] <= 2 * self.margin_m:
                raise ValueError(
                    f"BoundaryBuilder.high={tuple(high)!r}: must exceed low={tuple(low)!r} by more "
                    f"than 2 * margin = {2 * self.margin_m:g} in both coordinates"
                )
        self.low, self.high = tuple(lo), tuple(hi)
        self.register_buffer("normals", torch.tensor(_NORMALS, dtype=torch.float64))
        bounds = [
            hi[0] - self.margin_m,
            -(lo[0] + self.margin_m),
            hi[1] - self.margin_m,
            -(lo[1] + self.margin_m),
        ]
        self.register_buffer("bounds", torch.tensor(bounds, dtype=torch.float64))

    def barrier(self, state: ShieldState) -> Tensor:
        """`[B, N, 4]` distances inside the box (+x, -x, +y, -y walls)."""
        n, b = self.normals.to(state.xi), self.bounds.to(state.xi)
        return b - state.xi @ n.T

    def tightening(self, state: ShieldState) -> Tensor | None:
        r"""Robust form: a linear barrier with unit normals drops by at most the agent's
        prediction error `E`, so it is tightened by `E`, `[B, N, 4]`."""
        if not self.error:
            return None
        return torch.full_like(self.barrier(state), self.error)

    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            n = self.normals.to(state.xi)
            g = (state.dt2 * n).expand(state.batch_size, state.n_agents, 4, 2)
            h = self.eta * self.barrier(state)
            if self.error:
                h = h - self.error
            ones = torch.ones_like(h, dtype=torch.bool)
            return Rows(g=g, h=h, mask=ones, coupling="agent", norm=state.dt2)

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        n, b = self.normals.to(state.xi), self.bounds.to(state.xi)
        return (b - state.predict(u) @ n.T) - (1 - self.eta) * self.barrier(state)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        n = self.normals.to(state.xi)
        b = -state.dt2 * (direction @ n.T)
        return torch.zeros_like(b), b, self.eta * self.barrier(state)

    def extra_repr(self) -> str:
        return f"low={self.low}, high={self.high}, margin={self.margin_m}, eta={self.eta}"
