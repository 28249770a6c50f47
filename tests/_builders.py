"""Builders shared by the tests: the module docstring's user builder of
`safe_coverage/shield/constraints/base.py`."""

from __future__ import annotations

import torch

from safe_coverage.shield.constraints import ConstraintBuilder, Rows


class NoFlyZone(ConstraintBuilder):
    """The docstring's agent builder: `h(xi_i) = ||xi_i - c||^2 - r^2`, rows in `u` form
    (`linearize`) only, no `quadratic()`, so `stop_rows` and the local forms are the base
    class's."""

    name = "no_fly"
    coupling = "agent"

    def __init__(self, center, radius, *, eta=0.5):
        super().__init__(eta=eta)
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float64))
        self.radius = float(radius)

    def _h(self, xi):
        return ((xi - self.center.to(xi)) ** 2).sum(-1, keepdim=True) - self.radius**2

    def linearize(self, state):
        e = state.xi - self.center.to(state.xi)
        g = (-2 * state.dt2 * e).unsqueeze(-2)
        h = self.eta * self._h(state.xi) + (g * state.u_stop.unsqueeze(-2)).sum(-1)
        return Rows(g=g, h=h, mask=torch.ones_like(h, dtype=torch.bool), coupling="agent")

    def margin(self, state, u):
        return self._h(state.predict(u)) - (1 - self.eta) * self._h(state.xi)
