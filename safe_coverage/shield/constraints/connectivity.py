"""Connectivity maintenance on critical edges (paper eq. 14, 18, Definition 1, Remark 2).

.. math::

    h^c_{ij}(\\xi) = R_c^2 - \\|\\xi_{ij}\\|^2, \\qquad
    h^c_{ij}(\\xi_{k+1}) \\ge (1 - \\eta)\\, h^c_{ij}(\\xi_k), \\quad
    \\tilde e_{ij} \\in \\tilde E^c_i \\setminus \\tilde E^a_i .

**Critical robots** (Definition 1, on velocity-compensated positions, near radius
:math:`R_\\epsilon`): ``j`` is critical for ``i`` if it is a *far* neighbour,
:math:`R_\\epsilon < \\|\\xi_{ij}\\| \\le R_c`, and ``i`` and ``j`` share no common
*near* neighbour (:math:`\\|\\xi_{iq}\\| \\le R_\\epsilon` and
:math:`\\|\\xi_{jq}\\| \\le R_\\epsilon`). The relation is symmetric.

**Edge selection** (Remark 2): in a triangle ``i, j, k`` whose three edges are all
critical, the strictly shortest edge is dropped (the other two keep ``i`` and ``j``
connected through ``k``).

Lemma 2 (with :math:`v_{max} \\le (R_c - R_\\epsilon) / (6 \\Delta t)`) makes the
maintained edges a sufficient proxy for connectivity; joint mode additionally
checks the predicted graph itself (:meth:`ConnectivityBuilder.joint_requirement`).

The condition is *concave* in ``u``: its linearisation at the stop action is not
conservative (the certificate covers that). For decentralized mode each agent
certifies the midpoint disc

.. math::

    \\big\\|\\tfrac12 \\xi_{ij} + \\Delta t^2 (u_i - u_{stop,i})\\big\\|^2
    \\le \\tfrac14 \\big(\\|\\xi_{ij}\\|^2 + \\eta\\, h^c_{ij}(\\xi_k)\\big),

which both agents satisfying implies the exact pairwise condition (triangle
inequality), and whose linearisation is exactly half of the pair's linear row.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import ConstraintBuilder, Rows, ShieldState, check_positive, dot, first_crossing, sqnorm

__all__ = ["ConnectivityBuilder", "critical_edges", "graph_connected"]


def graph_connected(adj: Tensor) -> Tensor:
    """``[B]`` bool: the undirected graph with bool adjacency ``[B, N, N]`` is connected."""
    n = adj.shape[-1]
    if n <= 1:
        return torch.ones(adj.shape[:-2], dtype=torch.bool, device=adj.device)
    eye = torch.eye(n, dtype=torch.bool, device=adj.device)
    r = (adj | eye).to(torch.float32)
    steps = 1
    while steps < n - 1:
        r = (r @ r).clamp_max_(1.0)
        steps *= 2
    return (r[..., 0, :] > 0).all(-1)


def critical_edges(
    dist2: Tensor, comm_radius: float, near_radius: float, *, triangle_rule: bool = True
) -> tuple[Tensor, Tensor]:
    """Critical robots (Definition 1) and the Remark 2 edge selection.

    Args:
        dist2: ``[B, N, N]`` squared distances on :math:`\\xi` (zero diagonal).
        comm_radius: :math:`R_c` [m].
        near_radius: :math:`R_\\epsilon` [m].

    Keyword Args:
        triangle_rule: drop the shortest edge of every all-critical triangle.

    Returns:
        ``(critical, kept)``: bool ``[B, N, N]`` symmetric matrices; ``kept`` is
        ``critical`` minus the dropped edges.
    """
    n = dist2.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=dist2.device)
    nbr = (dist2 <= comm_radius**2) & ~eye
    near = nbr & (dist2 <= near_radius**2)
    far = nbr & ~near
    nf = near.to(torch.float32)
    common_near = (nf @ nf) > 0  # exists q near to both i and j
    critical = far & ~common_near
    if not triangle_rule or n < 3:
        return critical, critical
    c_ij = critical.unsqueeze(-1)  # [B, i, j, 1]
    c_jk = critical.unsqueeze(-3)  # [B, 1, j, k]
    c_ik = critical.unsqueeze(-2)  # [B, i, 1, k]
    d_ij = dist2.unsqueeze(-1)
    shortest = (d_ij < dist2.unsqueeze(-3)) & (d_ij < dist2.unsqueeze(-2))
    dropped = (c_ij & c_jk & c_ik & shortest).any(-1)
    return critical, critical & ~dropped


class ConnectivityBuilder(ConstraintBuilder):
    """Maintains the critical communication edges (and, in joint mode, connectivity).

    Args:
        comm_radius: :math:`R_c` [m].
        near_radius: :math:`R_\\epsilon` [m], ``0 < R_eps < R_c``.

    Keyword Args:
        edges: ``"critical"`` (the paper: critical edges minus Remark 2's dropped ones)
            or ``"all"`` (every current edge; stronger, restricts coverage more).
        triangle_rule: apply Remark 2's edge selection (``edges="critical"`` only).
        check_graph: in joint mode, also require the predicted graph on
            :math:`\\xi_{k+1}` to be connected (the requirement, not only its proxy).
        eta: the CBF rate in (0, 1].

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.dynamics import DoubleIntegrator
        >>> from safe_coverage.shield.constraints import ConnectivityBuilder, ShieldState
        >>> x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]]], dtype=torch.float64)
        >>> s = ShieldState(x, torch.zeros_like(x), x.new_zeros(1, 0, 2), DoubleIntegrator(0.5, 1.0, 2.0))
        >>> ConnectivityBuilder(6.0, 3.0).active(s)  # pairs (0,1), (0,2), (1,2)
        tensor([[ True, False,  True]])
    """

    name = "connectivity"
    coupling = "pair"
    convex = False

    def __init__(
        self,
        comm_radius: float,
        near_radius: float,
        *,
        edges: str = "critical",
        triangle_rule: bool = True,
        check_graph: bool = True,
        eta: float = 0.5,
    ):
        super().__init__(eta=eta)
        self.comm_radius = check_positive("ConnectivityBuilder", "comm_radius", comm_radius)
        self.near_radius = check_positive("ConnectivityBuilder", "near_radius", near_radius)
        if self.near_radius >= self.comm_radius:
            raise ValueError(
                f"ConnectivityBuilder.near_radius={near_radius!r}: must be < comm_radius = {comm_radius!r}"
            )
        if edges not in ("critical", "all"):
            raise ValueError(
                f"ConnectivityBuilder.edges={edges!r}; accepted values: 'critical', 'all'"
            )
        self.edges = edges
        self.triangle_rule = bool(triangle_rule)
        self.check_graph = bool(check_graph)

    # --- which edges ------------------------------------------------------------------------
    def critical_matrix(self, state: ShieldState) -> tuple[Tensor, Tensor]:
        """``(critical, kept)`` bool ``[B, N, N]`` on :math:`\\xi_k` (see :func:`critical_edges`)."""
        return state.memo(
            f"critical/{id(self)}",
            lambda: critical_edges(
                state.dist2, self.comm_radius, self.near_radius, triangle_rule=self.triangle_rule
            ),
        )

    def active(self, state: ShieldState) -> Tensor:
        """``[B, P]`` bool: the pair's edge is maintained this step."""

        def build() -> Tensor:
            if self.edges == "all":
                return state.pair_dist2 <= self.comm_radius**2
            kept = self.critical_matrix(state)[1]
            return kept[:, state.pairs.i, state.pairs.j]

        return state.memo(f"connectivity_active/{id(self)}", build)

    def barrier(self, state: ShieldState) -> Tensor:
        """:math:`h^c_{ij}(\\xi_k)` for every pair, ``[B, P]``."""
        return self.comm_radius**2 - state.pair_dist2

    # --- the builder protocol -----------------------------------------------------------------
    def linearize(self, state: ShieldState) -> Rows:
        g = (2.0 * state.dt2) * state.pair_diff
        du = state.pairwise(state.u_stop)
        h = self.eta * self.barrier(state) + dot(g, du)
        return Rows(
            g=g.unsqueeze(-2),
            h=h.unsqueeze(-1),
            mask=self.active(state).unsqueeze(-1),
            coupling="pair",
        )

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        d1 = state.pairwise(state.predict(u))
        m = self.comm_radius**2 - sqnorm(d1) - (1 - self.eta) * self.barrier(state)
        return torch.where(self.active(state), m, math.inf).unsqueeze(-1)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        dd = state.pairwise(direction)
        act = self.active(state)
        a = -(state.dt2 * state.dt2) * sqnorm(dd)
        b = (-2.0 * state.dt2) * dot(state.pair_diff, dd)
        c = self.eta * self.barrier(state)
        zero = torch.zeros_like(a)
        return (
            torch.where(act, a, zero).unsqueeze(-1),
            torch.where(act, b, zero).unsqueeze(-1),
            torch.where(act, c, math.inf).unsqueeze(-1),
        )

    def _local_geometry(self, state: ShieldState) -> tuple[Tensor, Tensor, Tensor]:
        def build():
            pairs = state.pairs
            B, N = state.batch_size, state.n_agents
            sp = pairs.slot_pair.reshape(-1)
            sign = pairs.slot_sign.to(state.dtype).reshape(1, N, N - 1, 1)
            d = state.pair_diff[:, sp].reshape(B, N, N - 1, 2) * sign  # xi_i - xi_other
            c = (0.25 * self.eta) * self.barrier(state)[:, sp].reshape(B, N, N - 1)
            act = self.active(state)[:, sp].reshape(B, N, N - 1)
            return d, c, act

        return state.memo(f"connectivity_local/{id(self)}", build)

    def local_margin(self, state: ShieldState, u: Tensor) -> Tensor:
        d, c, act = self._local_geometry(state)
        delta = (state.dt2 * (u - state.u_stop)).unsqueeze(-2)  # [B, N, 1, 2]
        m = c + 0.25 * sqnorm(d) - sqnorm(0.5 * d + delta)
        return torch.where(act, m, math.inf)

    def local_quadratic(
        self, state: ShieldState, direction: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        d, c, act = self._local_geometry(state)
        dd = direction.unsqueeze(-2)
        a = -(state.dt2 * state.dt2) * sqnorm(dd).expand_as(c)
        b = -state.dt2 * dot(d, dd)
        zero = torch.zeros_like(c)
        return torch.where(act, a, zero), torch.where(act, b, zero), torch.where(act, c, math.inf)

    # --- the requirement itself (joint mode) ------------------------------------------------------
    def joint_requirement(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """Largest ``alpha' <= alpha`` keeping the predicted graph connected, ``[B]``.

        Applies where the graph on :math:`\\xi_k` is connected. If the graph on
        :math:`\\xi_{k+1}(u_{stop} + \\alpha d)` is disconnected, ``alpha`` is pulled back
        to the bottleneck of the edges present now: every current edge stays within
        :math:`R_c` on an interval :math:`[0, t_{ij}]` (a concave quadratic in alpha),
        and the graph of edges with :math:`t_{ij} \\ge \\tau` is connected for the
        largest such :math:`\\tau` -- exactly, no bisection.
        """
        if not self.check_graph or state.n_agents < 2:
            return alpha
        rc2 = self.comm_radius**2
        present = state.pair_dist2 <= rc2  # [B, P]
        now = state.memo(
            f"connected_now/{id(self)}",
            lambda: graph_connected(state.pairs_to_matrix(present, False)),
        )
        dd = state.pairwise(direction)
        d1 = state.pair_diff + (state.dt2 * alpha).view(-1, 1, 1) * dd
        pred = graph_connected(state.pairs_to_matrix(sqnorm(d1) <= rc2, False))
        bad = now & ~pred
        if not bool(bad.any()):
            return alpha
        a = -(state.dt2 * state.dt2) * sqnorm(dd)
        b = (-2.0 * state.dt2) * dot(state.pair_diff, dd)
        c = rc2 - state.pair_dist2
        t = torch.where(present, first_crossing(a, b, c), -math.inf)  # [B, P]
        B, P = t.shape[0], t.shape[1]
        keep = present.unsqueeze(1) & (t.unsqueeze(1) >= t.unsqueeze(2))  # [B, cand, P]
        adj = state.pairs_to_matrix(keep.reshape(B * P, P), False)
        ok = graph_connected(adj).reshape(B, P) & present
        bottleneck = torch.where(ok, t, -math.inf).amax(-1).clamp(min=0.0)
        limited = torch.minimum(alpha, bottleneck * (1 - 1e-9))
        return torch.where(bad, limited, alpha)

    def extra_repr(self) -> str:
        return (
            f"comm_radius={self.comm_radius}, near_radius={self.near_radius}, edges={self.edges!r}, "
            f"triangle_rule={self.triangle_rule}, check_graph={self.check_graph}, eta={self.eta}"
        )
