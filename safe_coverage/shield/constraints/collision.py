"""Pairwise collision avoidance between UAVs (paper eq. 15, 19).

$$
h^a_{ij}(\\xi) = \\|\\xi_{ij}\\|^2 - 4 R_m^2, \\qquad
h^a_{ij}(\\xi_{k+1}) \\ge (1 - \\eta)\\, h^a_{ij}(\\xi_k), \\quad j \\in \\tilde{\\mathcal N}_i ,
$$

with $\\tilde{\\mathcal N}_i = \\{j : \\|\\xi_{ij}\\| \\le R_c\\}$ the neighbours on
the velocity-compensated positions. The condition is convex in `u`, so its
linearisation at the stop action is conservative.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import ConstraintBuilder, Rows, ShieldState, check_positive, clamp_tiny, dot, sqnorm
from .neighbours import CUT_MARGIN

__all__ = ["CollisionBuilder"]


class CollisionBuilder(ConstraintBuilder):
    """Keeps every pair of UAVs at least `2 * uav_radius` apart (on $\\xi$).

    Args:
        uav_radius: $R_m$, the UAV's physical radius [m].

    Keyword Args:
        neighbour_radius: only pairs with $\\|\\xi_{ij}\\| \\le$ this radius are
            constrained (the paper's $R_c$); `None` constrains every pair.
        eta: the CBF rate in (0, 1].

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.dynamics import DoubleIntegrator
        >>> from safe_coverage.shield.constraints import CollisionBuilder, ShieldState
        >>> s = ShieldState(torch.tensor([[[0.0, 0.0], [1.0, 0.0]]], dtype=torch.float64),
        ...                 torch.zeros(1, 2, 2, dtype=torch.float64),
        ...                 torch.zeros(1, 0, 2, dtype=torch.float64), DoubleIntegrator(0.5, 1.0, 2.0))
        >>> CollisionBuilder(0.2).barrier(s)  # ||xi_01||^2 - 4 R_m^2, [B, P]
        tensor([[0.8400]], dtype=torch.float64)
    """

    name = "collision"
    coupling = "pair"
    convex = True
    disturbed = "pair"

    def __init__(
        self, uav_radius: float, *, neighbour_radius: float | None = None, eta: float = 0.5
    ):
        super().__init__(eta=eta)
        self.uav_radius = check_positive("CollisionBuilder", "uav_radius", uav_radius)
        if neighbour_radius is not None:
            neighbour_radius = check_positive(
                "CollisionBuilder", "neighbour_radius", neighbour_radius
            )
            if neighbour_radius <= 2 * self.uav_radius:
                raise ValueError(
                    f"CollisionBuilder.neighbour_radius={neighbour_radius!r}: must exceed "
                    f"2 * uav_radius = {2 * self.uav_radius:g}"
                )
        self.neighbour_radius = neighbour_radius

    def barrier(self, state: ShieldState) -> Tensor:
        """$h^a_{ij}(\\xi_k)$ for every pair, `[B, P]`."""
        return state.pair_dist2 - (2 * self.uav_radius) ** 2

    def active(self, state: ShieldState) -> Tensor:
        """`[B, P]` bool: the pair is constrained this step (sparse pairs in joint mode: the
        pairs within `cut_radius`, which is at most `neighbour_radius`)."""

        def build() -> Tensor:
            if state.neighbours is not None:  # sparse pairs (joint mode): within the cut
                return state.pair_dist2 <= state.neighbours.cut(self) ** 2
            if self.neighbour_radius is None:
                return torch.ones_like(state.pair_dist2, dtype=torch.bool)
            return state.pair_dist2 <= self.neighbour_radius**2

        return state.memo(f"collision_active/{id(self)}", build, owner=self)

    def tightening(self, state: ShieldState) -> Tensor | None:
        r"""Robust form, for a pair prediction error $\|e\| \le E$ (`error`): the worst
        case of $\|p + e\|^2 \ge s^2$, $s^2 = 4R_m^2 + (1 - \eta) h$, is
        $\|p\| \ge s + E$, so the condition is tightened by $2 E s + E^2$, `[B, P, 1]`."""
        if not self.error:
            return None

        def build() -> Tensor:
            E = self.error
            s = ((2 * self.uav_radius) ** 2 + (1 - self.eta) * self.barrier(state)).clamp_min(0.0)
            t = (2.0 * E) * s.sqrt() + E * E
            return torch.where(self.active(state), t, torch.zeros_like(t)).unsqueeze(-1)

        return state.memo(f"collision_tightening/{id(self)}", build, owner=self)

    def local_tightening(self, state: ShieldState) -> Tensor | None:
        r"""Half of the pair's `tightening` per agent slot, `[B, N, N-1]` (sparse: per
        neighbour slot)."""
        if state.sparse and self.error:
            _, c, act = self._local_geometry(state)
            E, r2 = self.error, (2 * self.uav_radius) ** 2
            s = (r2 + (1 - self.eta) * (state.slot_dist2 - r2)).clamp_min(0.0)
            t = (2.0 * E) * s.sqrt() + E * E
            return torch.where(act, 0.5 * t, torch.zeros_like(t))
        t = self.tightening(state)
        return None if t is None else 0.5 * state.to_slots(t.squeeze(-1))

    def cut_radius(self, reach: float, dt: float, rule: str) -> float:
        r"""The pair's half row $\tfrac12 \eta h - \tfrac12 t + 2 \Delta t^2 \xi_{ij} \cdot \delta_i
        \ge 0$ holds for every $\|\delta_i\| \le \rho$ beyond

        $$
        d_{exact} = \frac{b + \sqrt{b^2 + \eta (\eta r^2 + E^2)}}{\eta}, \qquad
        b = 2 \Delta t^2 \rho + E, \quad r = 2 R_m ,
        $$

        (`"exact"`; `E` the robust pair error, `t <= 2 E d + E^2`); one step closes a pair
        by at most $2 \Delta t^2 \rho$, so beyond $d_{one} = r + 2 \Delta t^2 \rho + E$ it
        cannot touch (`"one_step"`). Both at most `neighbour_radius`."""
        r, E = 2 * self.uav_radius, self.error
        a = dt * dt * reach * (1 + CUT_MARGIN)
        if rule == "one_step":
            cut = r + 2 * a + E
        else:
            b = 2 * a + E
            cut = (b + math.sqrt(b * b + self.eta * (self.eta * r * r + E * E))) / self.eta
        if self.neighbour_radius is not None:
            cut = min(cut, self.neighbour_radius)
        return cut

    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            g = (-2.0 * state.dt2) * state.pair_diff
            h = self.eta * self.barrier(state)
            if self.error:
                h = h - self.tightening(state).squeeze(-1)
            return Rows(
                g=g.unsqueeze(-2),
                h=h.unsqueeze(-1),
                mask=self.active(state).unsqueeze(-1),
                coupling="pair",
                norm=((2.0 * state.dt2) * state.pair_dist).unsqueeze(-1),
            )

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        d1 = state.pairwise(state.predict(u))
        h1 = sqnorm(d1) - (2 * self.uav_radius) ** 2
        m = h1 - (1 - self.eta) * self.barrier(state)
        return torch.where(self.active(state), m, math.inf).unsqueeze(-1)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        dd = state.pairwise(direction)
        act = self.active(state)
        a = (state.dt2 * state.dt2) * sqnorm(dd)
        b = (2.0 * state.dt2) * dot(state.pair_diff, dd)
        c = self.eta * self.barrier(state)
        zero = torch.zeros_like(a)
        return (
            torch.where(act, a, zero).unsqueeze(-1),
            torch.where(act, b, zero).unsqueeze(-1),
            torch.where(act, c, math.inf).unsqueeze(-1),
        )

    # --- decentralized: the half rows, directly in slot form (cheaper than the generic split)
    def _local_geometry(self, state: ShieldState) -> tuple[Tensor, Tensor, Tensor]:
        """`(d = xi_i - xi_o [B, N, N-1, 2], eta h / 2 [B, N, N-1], active)` per agent slot."""

        def build():
            if state.sparse:  # the neighbour slots within this builder's cut radius
                d2 = state.slot_dist2
                c = (0.5 * self.eta) * (d2 - (2 * self.uav_radius) ** 2)
                act = state.slot_valid & (d2 <= state.neighbours.cut(self) ** 2)
                return state.slot_diff, c, act
            c = (0.5 * self.eta) * state.to_slots(self.barrier(state))
            return state.slot_diff, c, state.to_slots(self.active(state))

        return state.memo(f"collision_local/{id(self)}", build, owner=self)

    def local_margin(self, state: ShieldState, u: Tensor) -> Tensor:
        """Agent `i`'s half row `eta h / 2 + 2 dt^2 xi_io . delta_i >= 0`, `[B, N, N-1]`."""
        d, c, act = self._local_geometry(state)
        m = c + (2.0 * state.dt2) * dot(d, (u - state.u_stop).unsqueeze(-2))
        return torch.where(act, m, math.inf)

    def local_quadratic(
        self, state: ShieldState, direction: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        d, c, act = self._local_geometry(state)
        b = (2.0 * state.dt2) * dot(d, direction.unsqueeze(-2))
        zero = torch.zeros_like(c)
        return zero, torch.where(act, b, zero), torch.where(act, c, math.inf)

    def local_rows(self, state: ShieldState, share: float = 0.5) -> Rows:
        """Unit half rows `-d_hat . delta_i <= share * eta h / (2 dt^2 |d|)` per agent slot."""
        if share != 0.5:
            return super().local_rows(state, share)

        def build() -> Rows:
            d, c, act = self._local_geometry(state)
            if self.error:
                c = c - self.local_tightening(state)
            B, N = state.batch_size, state.n_agents
            dist = state.slot_dist2.sqrt() if state.sparse else state.to_slots(state.pair_dist)
            inv = 1.0 / clamp_tiny(dist)
            g = d * (-inv).unsqueeze(-1)
            h = c * (inv * (1.0 / (2.0 * state.dt2)))
            return Rows(
                g.reshape(B, N, -1, 2), h.reshape(B, N, -1), act.reshape(B, N, -1), "agent", 1.0
            )

        return state.memo(f"local_rows/{id(self)}", build, owner=self)

    def extra_repr(self) -> str:
        return f"uav_radius={self.uav_radius}, neighbour_radius={self.neighbour_radius}, eta={self.eta}"
