"""Speed limit after the step: $\\|v_k + \\Delta t\\, u_k\\| \\le v_{max}$.

$$
m(u) = v_{max}^2 - \\|v_k + \\Delta t\\, u\\|^2 \\ge 0 .
$$

A plain bound (no rate eta). The QP uses the inscribed regular polygon
(`sides` rows per agent, centred at the stop action, one vertex along the nominal
action's desired velocity change), so every QP-feasible point satisfies the exact
disc, which the certificate checks. Keeping $\\|v_{k+1}\\| \\le v_{max}$ also
means an env that clips the speed never alters the shielded prediction.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ._polygon import POLYGON_SHRINK, check_sides, polygon_normals, rotate_to
from .base import ConstraintBuilder, Rows, ShieldState, check_positive, dot, sqnorm

__all__ = ["VelocityLimit"]


class VelocityLimit(ConstraintBuilder):
    """Keeps $\\|v_{k+1}\\| \\le v_{max}$ for every agent.

    Args:
        v_max: speed bound [m/s].

    Keyword Args:
        sides: rows of the inscribed polygon in the QP (>= 3; the QP keeps
            $\\cos(\\pi / sides)$ of the radius in the worst direction).

    Examples:
        >>> VelocityLimit(1.0, sides=8).normals.shape
        torch.Size([8, 2])
    """

    name = "velocity"
    coupling = "agent"
    uses_eta = False
    disturbed = "velocity"

    def __init__(self, v_max: float, *, sides: int = 8):
        super().__init__()
        self.v_max = check_positive("VelocityLimit", "v_max", v_max)
        self.sides = check_sides("VelocityLimit", sides)
        self.register_buffer("normals", polygon_normals(self.sides))

    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            ref = (
                state.nominal - state.u_stop
                if state.nominal is not None
                else torch.zeros_like(state.u_stop)
            )
            g = rotate_to(self.normals.to(state.xi), ref)  # [B, N, M, 2]
            rad = self.speed / state.dt * (POLYGON_SHRINK * math.cos(math.pi / self.sides))
            h = torch.full(g.shape[:-1], rad, dtype=g.dtype, device=g.device)
            ones = torch.ones_like(h, dtype=torch.bool)
            return Rows(g=g, h=h, mask=ones, coupling="agent", norm=1.0)

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    @property
    def speed(self) -> float:
        """The speed the QP's polygon keeps: `v_max` minus the velocity error `error`."""
        return self.v_max - self.error if self.error else self.v_max

    def set_error(self, error: float) -> None:
        """A velocity prediction error `< v_max` (the robust speed disc is `v_max - error`)."""
        super().set_error(error)
        if self.error >= self.v_max:
            raise ValueError(
                f"VelocityLimit: the velocity error {error!r} must be < v_max = {self.v_max!r}"
            )

    def tightening(self, state: ShieldState) -> Tensor | None:
        r"""Robust form: $\|v_{k+1} + e\| \le v_{max}$ for every $\|e\| \le E$ is
        $\|v_{k+1}\| \le v_{max} - E$: tightened by $2 v_{max} E - E^2$, `[B, N, 1]`."""
        if not self.error:
            return None
        E = self.error
        return state.xi.new_full((state.batch_size, state.n_agents, 1), 2.0 * self.v_max * E - E * E)

    def reach(self, state: ShieldState) -> float:
        """The polygon is inscribed in `||u - u_stop|| <= speed / dt`."""
        return self.speed / state.dt

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        v1 = state.velocity + state.dt * u
        return (self.v_max**2 - sqnorm(v1)).unsqueeze(-1)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        w0 = state.velocity + state.dt * state.u_stop  # 0 up to rounding
        a = -(state.dt * state.dt) * sqnorm(direction)
        b = (-2.0 * state.dt) * dot(w0, direction)
        c = self.v_max**2 - sqnorm(w0)
        return a.unsqueeze(-1), b.unsqueeze(-1), c.unsqueeze(-1)

    def extra_repr(self) -> str:
        return f"v_max={self.v_max}, sides={self.sides}"
