"""Obstacle avoidance within sensing range (paper eq. 16, 20).

$$
h^o_{il}(\\xi) = \\|\\xi_i - p^{ob}_l\\|^2 - R_o^2, \\qquad
h^o_{il}(\\xi_{k+1}) \\ge (1 - \\eta)\\, h^o_{il}(\\xi_k), \\quad
l \\in \\check{\\mathcal N}_i = \\{l : \\|\\xi_i - p^{ob}_l\\| \\le R_s\\}.
$$

Obstacles are static point centres `[B, K, 2]`; rows with non-finite coordinates are
treated as absent (so a fixed `K` can be padded with NaN). Convex in `u`.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import ConstraintBuilder, Rows, ShieldState, check_positive, dot, sqnorm
from .neighbours import CUT_MARGIN

__all__ = ["ObstacleBuilder"]


class ObstacleBuilder(ConstraintBuilder):
    """Keeps every UAV at least `safe_distance` from every sensed obstacle centre.

    Args:
        safe_distance: $R_o$ [m].

    Keyword Args:
        sensing_radius: $R_s$ [m]; only obstacles within it (on $\\xi$)
            are constrained. `None` constrains every obstacle.
        eta: the CBF rate in (0, 1].

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.dynamics import DoubleIntegrator
        >>> from safe_coverage.shield.constraints import ObstacleBuilder, ShieldState
        >>> s = ShieldState(torch.zeros(1, 2, 2, dtype=torch.float64), torch.zeros(1, 2, 2, dtype=torch.float64),
        ...                 torch.tensor([[[1.0, 0.0]]], dtype=torch.float64), DoubleIntegrator(0.5, 1.0, 2.0))
        >>> ObstacleBuilder(0.5, sensing_radius=2.5).barrier(s)  # [B, N, K]
        tensor([[[0.7500],
                 [0.7500]]], dtype=torch.float64)
    """

    name = "obstacle"
    coupling = "agent"
    reads_obstacles = True
    convex = True
    disturbed = "agent"

    def __init__(
        self, safe_distance: float, *, sensing_radius: float | None = None, eta: float = 0.5
    ):
        super().__init__(eta=eta)
        self.safe_distance = check_positive("ObstacleBuilder", "safe_distance", safe_distance)
        if sensing_radius is not None:
            sensing_radius = check_positive("ObstacleBuilder", "sensing_radius", sensing_radius)
        self.sensing_radius = sensing_radius

    def _geometry(self, state: ShieldState) -> tuple[Tensor, Tensor, Tensor]:
        """`(p, e, act)`: the obstacle centres broadcastable to `e` (`[B, 1, K, 2]`; sparse:
        `[B, N, k_o, 2]`, the near obstacles of each agent), `e = xi_i - p_l` and the
        active mask, `[B, N, K | k_o]`."""

        def build():
            if state.sparse:
                nb = state.neighbours
                B, N, k = nb.obstacle.shape
                obs = torch.nan_to_num(state.obstacles, nan=0.0, posinf=0.0, neginf=0.0)
                p = obs.gather(1, nb.obstacle.reshape(B, -1, 1).expand(-1, -1, 2))
                p = p.reshape(B, N, k, 2)
                e = state.xi.unsqueeze(-2) - p
                act = nb.obstacle_valid & (sqnorm(e) <= nb.cut(self) ** 2)
                return p, e, act
            p = state.obstacles
            valid = torch.isfinite(p).all(-1)  # [B, K]
            p = torch.where(valid.unsqueeze(-1), p, torch.zeros_like(p))
            e = state.xi.unsqueeze(-2) - p.unsqueeze(-3)  # [B, N, K, 2]
            d2 = sqnorm(e)
            act = valid.unsqueeze(-2).expand_as(d2)
            if self.sensing_radius is not None:
                act = act & (d2 <= self.sensing_radius**2)
            return p.unsqueeze(-3), e, act

        return state.memo(f"obstacle_geometry/{id(self)}", build, owner=self)

    def barrier(self, state: ShieldState) -> Tensor:
        """$h^o_{il}(\\xi_k)$, `[B, N, K]` (absent obstacles: `+inf`)."""
        _, e, act = self._geometry(state)
        h = sqnorm(e) - self.safe_distance**2
        if state.sparse:
            return torch.where(state.neighbours.obstacle_valid, h, math.inf)
        valid = torch.isfinite(state.obstacles).all(-1).unsqueeze(-2)
        return torch.where(valid, h, math.inf)

    def active(self, state: ShieldState) -> Tensor:
        """`[B, N, K]` bool: obstacle `l` is sensed by UAV `i`."""
        return self._geometry(state)[2]

    def tightening(self, state: ShieldState) -> Tensor | None:
        r"""Robust form, for an agent prediction error $\|e\| \le E$ (`error`): the worst
        case of $\|p - o\|^2 \ge s^2$, $s^2 = R_o^2 + (1 - \eta) h$, is
        $\|p - o\| \ge s + E$: tightened by $2 E s + E^2$, `[B, N, K]`."""
        if not self.error:
            return None

        def build() -> Tensor:
            _, e, act = self._geometry(state)
            E = self.error
            r2 = self.safe_distance**2
            s = (r2 + (1 - self.eta) * (sqnorm(e) - r2)).clamp_min(0.0)
            t = (2.0 * E) * s.sqrt() + E * E
            return torch.where(act, t, torch.zeros_like(t))

        return state.memo(f"obstacle_tightening/{id(self)}", build, owner=self)

    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            if state.n_obstacles == 0:
                B, N = state.batch_size, state.n_agents
                z = state.xi.new_zeros(B, N, 0)
                return Rows(z.unsqueeze(-1).expand(B, N, 0, 2), z, z.bool(), "agent", 1.0)
            _, e, act = self._geometry(state)
            g = (-2.0 * state.dt2) * e
            e2 = sqnorm(e)
            h = self.eta * (e2 - self.safe_distance**2)
            if self.error:
                h = h - self.tightening(state)
            return Rows(g=g, h=h, mask=act, coupling="agent", norm=(2.0 * state.dt2) * e2.sqrt())

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        p, e, act = self._geometry(state)
        e1 = state.predict(u).unsqueeze(-2) - p
        r2 = self.safe_distance**2
        m = sqnorm(e1) - r2 - (1 - self.eta) * (sqnorm(e) - r2)
        return torch.where(act, m, math.inf)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        if state.n_obstacles == 0:  # nothing to check: skip the bookkeeping
            z = state.xi.new_zeros(state.batch_size, state.n_agents, 0)
            return z, z, z
        _, e, act = self._geometry(state)
        dd = direction.unsqueeze(-2)
        a = (state.dt2 * state.dt2) * sqnorm(dd).expand_as(act)
        b = (2.0 * state.dt2) * dot(e, dd)
        c = self.eta * (sqnorm(e) - self.safe_distance**2)
        zero = torch.zeros_like(b)
        return torch.where(act, a, zero), torch.where(act, b, zero), torch.where(act, c, math.inf)

    def cut_radius(self, reach: float, dt: float, rule: str) -> float:
        r"""The row $\eta h + 2 \Delta t^2 e \cdot \delta - t \ge 0$ ($e = \xi_i - p_l$)
        holds for every $\|\delta\| \le \rho$ beyond

        $$
        d_{exact} = \frac{b + \sqrt{b^2 + \eta (\eta R_o^2 + E^2)}}{\eta}, \qquad
        b = \Delta t^2 \rho + E ,
        $$

        (`"exact"`; the exact condition adds $\Delta t^4 \|\delta\|^2 \ge 0$); one step
        moves $\xi_i$ by at most $\Delta t^2 \rho$: $d_{one} = R_o + \Delta t^2 \rho + E$
        (`"one_step"`). Both at most `sensing_radius`."""
        R, E = self.safe_distance, self.error
        a = dt * dt * reach * (1 + CUT_MARGIN)
        if rule == "one_step":
            cut = R + a + E
        else:
            b = a + E
            cut = (b + math.sqrt(b * b + self.eta * (self.eta * R * R + E * E))) / self.eta
        if self.sensing_radius is not None:
            cut = min(cut, self.sensing_radius)
        return cut

    def extra_repr(self) -> str:
        return f"safe_distance={self.safe_distance}, sensing_radius={self.sensing_radius}, eta={self.eta}"
