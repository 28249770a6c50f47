"""Connectivity maintenance on critical edges (paper eq. 14, 18, Definition 1, Remark 2).

$$
h^c_{ij}(\\xi) = R_c^2 - \\|\\xi_{ij}\\|^2, \\qquad
h^c_{ij}(\\xi_{k+1}) \\ge (1 - \\eta)\\, h^c_{ij}(\\xi_k), \\quad
\\tilde e_{ij} \\in \\tilde E^c_i \\setminus \\tilde E^a_i .
$$

**Critical robots** (Definition 1, on velocity-compensated positions, near radius
$R_\\epsilon$): `j` is critical for `i` if it is a *far* neighbour,
$R_\\epsilon < \\|\\xi_{ij}\\| \\le R_c$, and `i` and `j` share no common
*near* neighbour ($\\|\\xi_{iq}\\| \\le R_\\epsilon$ and
$\\|\\xi_{jq}\\| \\le R_\\epsilon$). The relation is symmetric.

**Edge selection** (Remark 2): in a triangle `i, j, k` whose three edges are all
critical, the strictly shortest edge is dropped (the other two keep `i` and `j`
connected through `k`).

Lemma 2 (with $v_{max} \\le (R_c - R_\\epsilon) / (6 \\Delta t)$) makes the
maintained edges a sufficient proxy for connectivity; joint mode additionally
checks the predicted graph itself (`ConnectivityBuilder.joint_requirement`).

The condition is *concave* in `u`: its linearisation at the stop action is not
conservative (the certificate covers that). For decentralized mode each agent
certifies the midpoint disc

$$
\\big\\|\\tfrac12 \\xi_{ij} + \\Delta t^2 (u_i - u_{stop,i})\\big\\|^2
\\le \\tfrac14 \\big(\\|\\xi_{ij}\\|^2 + \\eta\\, h^c_{ij}(\\xi_k)\\big),
$$

which both agents satisfying implies the exact pairwise condition (triangle
inequality), and whose linearisation is exactly half of the pair's linear row.

**Linearisation** (`linearization=`). Since
$\\xi_{ij}(k+1) = \\xi_{ij} + \\Delta t^2 (\\delta_i - \\delta_j)$ with
$\\delta = u - u_{stop}$, the exact condition is the disc
$\\|\\xi_{ij} + \\Delta t^2 (\\delta_i - \\delta_j)\\|^2 \\le \\|\\xi_{ij}\\|^2 + \\eta\\, h^c_{ij}$
(and the midpoint disc above for one agent).

- `"tangent"` (the paper): its tangent at the stop action, one row per edge. Not
  conservative: tangential motion passes the row and breaks the disc, so the
  certificate pulls back (with random actions, 40-70 % of steps fall back).
- `"conservative"` (default): `2 * chords` chords of a polygon inscribed in the disc,
  its vertices at angles `0, +-phi, ..., +-chords*phi` from the stop action's
  direction, spread over the arc that the QP can reach this step (`reach`, from the
  speed and acceleration bounds; the whole circle without them). Every point the QP
  may return satisfies the disc, so the certificate rarely acts; the stop action stays
  feasible (see `chord_fan`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .._checks import check_int
from ._polygon import POLYGON_SHRINK, chord_fan
from .base import ConstraintBuilder, Rows, ShieldState, check_positive, dot, first_crossing, sqnorm
from .neighbours import CUT_MARGIN, spanning_forest_slots

__all__ = [
    "ConnectivityBuilder",
    "EDGE_RULES",
    "spanning_tree_edges",
    "critical_edges",
    "critical_pairs",
    "graph_connected",
    "graph_reachability",
    "LINEARIZATIONS",
]

#: Accepted values of `ConnectivityBuilder(linearization=...)`.
LINEARIZATIONS = ("conservative", "tangent")

#: Accepted values of `ConnectivityBuilder(edges=...)`.
EDGE_RULES = ("critical", "all", "mst")


def graph_reachability(adj: Tensor) -> Tensor:
    """Bool `[..., N, N]`: `True` where j is in i's connected component (i included), for
    the undirected graph with bool adjacency `adj [..., N, N]`.

    Repeated squaring of `A | I` (exact, no eigenvalues, no loop that waits for the data):
    after `s` squarings an entry counts the paths of up to `2^s` edges, and
    `ceil(log2(N - 1))` squarings span the longest path. The communication graph's
    `safe_coverage.envs.graph.reachability` is this routine.
    """
    n = adj.shape[-1]
    eye = torch.eye(n, dtype=torch.bool, device=adj.device)
    r = (adj | eye).to(torch.float32)
    steps = 1
    while steps < n - 1:
        r = (r @ r).clamp_max_(1.0)
        steps *= 2
    return r > 0


def graph_connected(adj: Tensor) -> Tensor:
    """`[B]` bool: the undirected graph with bool adjacency `[B, N, N]` is connected
    (every agent reaches agent 0, `graph_reachability`)."""
    n = adj.shape[-1]
    if n <= 1:
        return torch.ones(adj.shape[:-2], dtype=torch.bool, device=adj.device)
    return graph_reachability(adj)[..., 0, :].all(-1)


def spanning_tree_edges(dist2: Tensor, radius: float) -> Tensor:
    """The minimum spanning forest of the communication graph (batched Prim).

    Edges are the pairs with `dist2 <= radius**2`, weighted by their distance. Ties:
    of equally close agents the lower index joins the tree first, and an agent equally
    close to several tree agents links to the one that joined first. Keeping every
    forest edge within `R_c` keeps each connected component connected, and any other
    edge may break.

    Args:
        dist2: `[B, N, N]` squared distances (zero diagonal).
        radius: the communication radius [m].

    Returns:
        bool `[B, N, N]`, symmetric: the forest's edges (`N - c` per env with `c`
        components).

    Examples:
        >>> x = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]])
        >>> spanning_tree_edges(torch.cdist(x, x).square(), 6.0)[0].int()
        tensor([[0, 1, 0],
                [1, 0, 1],
                [0, 1, 0]], dtype=torch.int32)
    """
    B, n = dist2.shape[0], dist2.shape[-1]
    dev = dist2.device
    eye = torch.eye(n, dtype=torch.bool, device=dev)
    w = dist2.masked_fill((dist2 > radius**2) | eye, float("inf"))
    inf = torch.full((B, n), float("inf"), dtype=dist2.dtype, device=dev)
    in_tree = torch.zeros(B, n, dtype=torch.bool, device=dev)
    in_tree[:, 0] = True
    best = w[:, 0].clone()  # cheapest link of every node to the tree
    parent = torch.zeros(B, n, dtype=torch.long, device=dev)
    tree = torch.zeros(B, n, n, dtype=torch.bool, device=dev)
    rows = torch.arange(B, device=dev)
    for _ in range(n - 1):
        cand = torch.where(in_tree, inf, best)
        j = cand.argmin(-1)  # [B]
        linked = torch.isfinite(cand[rows, j])
        # no finite link: a new component; its root is the lowest node outside the tree
        j = torch.where(linked, j, (~in_tree).to(torch.int8).argmax(-1))
        pj = parent[rows, j]
        tree[rows, j, pj] |= linked
        tree[rows, pj, j] |= linked
        in_tree[rows, j] = True
        wj = w[rows, j]
        better = wj < best
        best = torch.where(better, wj, best)
        parent = torch.where(better, j.unsqueeze(-1), parent)
    return tree


def critical_edges(
    dist2: Tensor, comm_radius: float, near_radius: float, *, triangle_rule: bool = True
) -> tuple[Tensor, Tensor]:
    """Critical robots (Definition 1) and the Remark 2 edge selection.

    Args:
        dist2: `[B, N, N]` squared distances on $\\xi$ (zero diagonal).
        comm_radius: $R_c$ [m].
        near_radius: $R_\\epsilon$ [m].

    Keyword Args:
        triangle_rule: drop the shortest edge of every all-critical triangle.

    Returns:
        `(critical, kept)`: bool `[B, N, N]` symmetric matrices; `kept` is
        `critical` minus the dropped edges.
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


def critical_pairs(
    pair_dist2: Tensor,
    third_ik: Tensor,
    third_jk: Tensor,
    comm_radius: float,
    near_radius: float,
    *,
    triangle_rule: bool = True,
) -> tuple[Tensor, Tensor]:
    """`critical_edges` on the pairs `i < j` (same result, no `[B, N, N, N]` tensors).

    Args:
        pair_dist2: `[B, P]` squared distances of the pairs on $\\xi$.
        third_ik, third_jk: `[P, N-2]` for pair `(i, j)` and each third agent `k`,
            the pairs `(i, k)` and `(j, k)` (`PairIndex`).
        comm_radius: $R_c$ [m].
        near_radius: $R_\\epsilon$ [m].

    Keyword Args:
        triangle_rule: drop the shortest edge of every all-critical triangle.

    Returns:
        `(critical, kept)`: bool `[B, P]`.
    """
    B, P = pair_dist2.shape
    T = third_ik.shape[-1]
    near = pair_dist2 <= near_radius**2
    far = (pair_dist2 <= comm_radius**2) & ~near
    if T == 0:
        return far, far
    fi, fj = third_ik.reshape(-1), third_jk.reshape(-1)
    # float products / maxima: much cheaper on CPU than bool ops on short broadcast dims
    nf = near.to(pair_dist2.dtype)
    common = (nf.index_select(1, fi) * nf.index_select(1, fj)).view(B, P, T).amax(-1) > 0
    critical = far & ~common
    if not triangle_rule:
        return critical, critical
    cf = critical.to(pair_dist2.dtype)
    both = (cf.index_select(1, fi) * cf.index_select(1, fj)).view(B, P, T)
    other = torch.minimum(pair_dist2.index_select(1, fi), pair_dist2.index_select(1, fj))
    shortest = pair_dist2.unsqueeze(-1) < other.view(B, P, T)
    dropped = (both * shortest).amax(-1) > 0
    return critical, critical & ~dropped


class ConnectivityBuilder(ConstraintBuilder):
    """Maintains the critical communication edges (and, in joint mode, connectivity).

    Args:
        comm_radius: $R_c$ [m].
        near_radius: $R_\\epsilon$ [m], `0 < R_eps < R_c`.

    Keyword Args:
        edges: `"critical"` (the paper: critical edges minus Remark 2's dropped ones),
            `"all"` (every current edge; stronger, restricts coverage more) or
            `"mst"` (the edges of the minimum spanning forest of the current graph on
            $\\xi_k$: `N - 1` edges for a connected team, any other edge may
            break; not the paper's, see docs/shield.md "Which edges are kept").
        triangle_rule: apply Remark 2's edge selection (`edges="critical"` only).
        check_graph: in joint mode, also require the predicted graph on
            $\\xi_{k+1}$ to be connected (the requirement, not only its proxy).
        linearization: the QP rows, `"conservative"` (chords of an inscribed polygon of
            the exact disc, over the arc the QP can reach: inner, the certificate rarely
            acts) or `"tangent"` (the paper's tangent at the stop action, one row per
            edge: not conservative, the certificate pulls back). See the module docstring.
        chords: chords per side of the conservative fan (`2 * chords` rows per edge).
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
    disturbed = "pair"

    def __init__(
        self,
        comm_radius: float,
        near_radius: float,
        *,
        edges: str = "critical",
        triangle_rule: bool = True,
        check_graph: bool = True,
        linearization: str = "conservative",
        chords: int = 1,
        eta: float = 0.5,
        neighbour_radius: float | None = None,
    ):
        super().__init__(eta=eta)
        self.comm_radius = check_positive("ConnectivityBuilder", "comm_radius", comm_radius)
        # Who counts as a neighbour (an edge to keep) may be wider than the barrier's radius:
        # with a barrier at R_c - margin and neighbours up to R_c, a pair that rounding pushed
        # past the barrier is still held (stop-action safe) instead of silently dropped.
        self.neighbour_radius = (
            self.comm_radius
            if neighbour_radius is None
            else check_positive("ConnectivityBuilder", "neighbour_radius", neighbour_radius)
        )
        if self.neighbour_radius < self.comm_radius:
            raise ValueError(
                f"ConnectivityBuilder.neighbour_radius={neighbour_radius!r}: must be >= comm_radius = {comm_radius!r}"
            )
        self.near_radius = check_positive("ConnectivityBuilder", "near_radius", near_radius)
        if self.near_radius >= self.comm_radius:
            raise ValueError(
                f"ConnectivityBuilder.near_radius={near_radius!r}: must be < comm_radius = {comm_radius!r}"
            )
        if edges not in EDGE_RULES:
            raise ValueError(
                f"ConnectivityBuilder.edges={edges!r}; accepted values: {list(EDGE_RULES)}"
            )
        self.edges = edges
        self.triangle_rule = bool(triangle_rule)
        self.check_graph = bool(check_graph)
        if linearization not in LINEARIZATIONS:
            raise ValueError(
                f"ConnectivityBuilder.linearization={linearization!r}; accepted values: {list(LINEARIZATIONS)}"
            )
        self.linearization = linearization
        self.chords = check_int("ConnectivityBuilder", "chords", chords, minimum=1)

    def check_dynamics(self, dynamics) -> str | None:
        """Lemma 2: the critical edges are a sufficient proxy for connectivity when
        $v_{max} \\le (R_c - R_\\epsilon) / (6 \\Delta t)$; the text of the warning otherwise."""
        bound = (self.comm_radius - self.near_radius) / (6 * dynamics.dt)
        if dynamics.v_max <= bound + 1e-12:
            return None
        return (
            f"v_max={dynamics.v_max} breaks Lemma 2's bound v_max <= (R_c - R_eps)/(6 dt) = "
            f"{bound:g}; the critical-edge barrier is then not a sufficient proxy for "
            "connectivity (joint mode still checks the graph)"
        )

    # --- which edges ------------------------------------------------------------------------
    def critical_pairs(self, state: ShieldState) -> tuple[Tensor, Tensor]:
        """`(critical, kept)` bool `[B, P]` on $\\xi_k$ (see `critical_pairs`)."""
        return state.memo(
            f"critical/{id(self)}",
            lambda: critical_pairs(
                state.pair_dist2,
                state.pairs.third_ik,
                state.pairs.third_jk,
                self.neighbour_radius,
                self.near_radius,
                triangle_rule=self.triangle_rule,
            ),
            owner=self,
        )

    def active(self, state: ShieldState) -> Tensor:
        """`[B, P]` bool: the pair's edge is maintained this step."""

        def build() -> Tensor:
            if self.edges == "all":
                return state.pair_dist2 <= self.neighbour_radius**2
            if self.edges == "mst":
                tree = spanning_tree_edges(state.dist2, self.neighbour_radius)
                return tree[:, state.pairs.i, state.pairs.j]
            return self.critical_pairs(state)[1]

        return state.memo(f"connectivity_active/{id(self)}", build, owner=self)

    def allowed_decrease(self, state: ShieldState) -> Tensor:
        """How much `h` may drop this step: `eta * max(h(xi_k), 0)`, `[B, P]`.

        For `h >= 0` this is eq. (18). An edge inside the safety-margin band
        (`R_c - margin < ||xi_ij|| <= neighbour_radius`, so `h < 0` for the barrier at
        `R_c - margin` while the env's own edge still exists) must merely not decrease:
        the stop action satisfies that, so such a state is not "unsafe".
        """
        return self.eta * self.barrier(state).clamp_min(0.0)

    def barrier(self, state: ShieldState) -> Tensor:
        """$h^c_{ij}(\\xi_k)$ for every pair, `[B, P]`."""
        return self.comm_radius**2 - state.pair_dist2

    def _disc(self, state: ShieldState) -> Tensor:
        r"""$t = \sqrt{\|\xi_{ij}\|^2 + \eta\, h^+}$, the radius of the exact disc, `[B, P]`."""
        return state.memo(
            f"connectivity_disc/{id(self)}",
            lambda: (state.pair_dist2 + self.allowed_decrease(state)).sqrt(),
            owner=self,
        )

    def tightening(self, state: ShieldState) -> Tensor | None:
        r"""Robust form, for a pair prediction error $\|e\| \le E$ (`error`): the worst
        case of $\|p + e\| \le t$ is $\|p\| \le t - E$ (the disc's radius shrinks by
        `E`), so the condition $t^2 - \|p\|^2 \ge 0$ is tightened by $2 E t - E^2$,
        `[B, P, 1]`."""
        if not self.error:
            return None

        def build() -> Tensor:
            E = self.error
            t = self._disc(state)
            t = (2.0 * E) * t - E * E
            return torch.where(self.active(state), t, torch.zeros_like(t)).unsqueeze(-1)

        return state.memo(f"connectivity_tightening/{id(self)}", build, owner=self)

    def local_tightening(self, state: ShieldState) -> Tensor | None:
        r"""The midpoint disc's radius shrinks by `E / 2`: a quarter of the pair's
        `tightening` per agent slot, `[B, N, N-1]` (sparse: per neighbour slot)."""
        if state.sparse and self.error:
            d, c, act = self._local_geometry(state)
            E = self.error
            t = (sqnorm(d) + 4.0 * c).sqrt()  # the disc radius sqrt(d^2 + eta h^+)
            t = 0.25 * ((2.0 * E) * t - E * E)
            return torch.where(act, t, torch.zeros_like(t))
        t = self.tightening(state)
        return None if t is None else 0.25 * state.to_slots(t.squeeze(-1))

    @property
    def graph_radius(self) -> float:
        r"""The radius of the predicted graph the joint requirement checks: `comm_radius`
        minus the pair prediction error."""
        return self.comm_radius - self.error if self.error else self.comm_radius

    # --- the builder protocol -----------------------------------------------------------------
    def stop_rows(self, state: ShieldState) -> Rows:
        def build() -> Rows:
            act = self.active(state).unsqueeze(-1)
            if self.linearization == "tangent":
                g = (2.0 * state.dt2) * state.pair_diff
                h = self.allowed_decrease(state)
                if self.error:
                    h = h - self.tightening(state).squeeze(-1)
                norm = ((2.0 * state.dt2) * state.pair_dist).unsqueeze(-1)
                return Rows(g.unsqueeze(-2), h.unsqueeze(-1), act, "pair", norm)
            # disc in z = dt^2 (delta_i - delta_j): ||xi_ij + z||^2 <= ||xi_ij||^2 + eta h
            d2 = state.pair_dist2
            reach = state.reach_bound()
            if isinstance(reach, Tensor):  # ||delta_i - delta_j|| <= reach_i + reach_j
                reach = reach.index_select(1, state.pairs.i) + reach.index_select(1, state.pairs.j)
            radius = (d2 + self.allowed_decrease(state)).sqrt()
            if self.error:  # the robust disc (the stop action may lie outside it; the fan's
                # vertex on the axis, where the answer may now land, shrunk like the others)
                radius = (radius - self.error).clamp_min(0.0) * POLYGON_SHRINK
            n, slack = chord_fan(state.pair_diff, d2.sqrt(), radius, state.dt2 * reach, self.chords)
            g = state.dt2 * n  # [B, P, 2K, 2] acting on delta_i - delta_j
            return Rows(g, slack, act.expand_as(slack), "pair", state.dt2)

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def linearize(self, state: ShieldState) -> Rows:
        return self.u_form(state, self.stop_rows(state))

    def local_rows(self, state: ShieldState, share: float = 0.5) -> Rows:
        """Per-agent rows for decentralized mode (see `ConstraintBuilder.local_rows`).

        `"tangent"`: half of the pair row (the tangent of the midpoint disc).
        `"conservative"`: the chord fan of agent `i`'s midpoint disc
        $\\|\\tfrac12 \\xi_{ij} + \\Delta t^2 \\delta_i\\|^2 \\le \\tfrac14 (\\|\\xi_{ij}\\|^2 + \\eta h)$.
        """
        if self.linearization == "tangent":
            return super().local_rows(state, share)

        def build():
            d, c, act = self._local_geometry(state)  # d = xi_i - xi_o, c = eta h / 4
            B, N = state.batch_size, state.n_agents
            d2 = sqnorm(d)
            reach = state.reach_bound()
            if isinstance(reach, Tensor):
                reach = reach.unsqueeze(-1)
            radius = (0.25 * d2 + c.clamp_min(0.0)).sqrt()
            if self.error:
                radius = (radius - 0.5 * self.error).clamp_min(0.0) * POLYGON_SHRINK
            n, slack = chord_fan(
                d,
                0.5 * d2.sqrt(),
                radius,
                state.dt2 * reach,
                self.chords,
            )
            k = n.shape[-2]  # unit rows n . delta_i <= slack / dt^2
            mask = act.unsqueeze(-1).expand(B, N, act.shape[-1], k).reshape(B, N, -1)
            h = slack.reshape(B, N, -1) * (1.0 / state.dt2)
            return Rows(n.reshape(B, N, -1, 2), h, mask, "agent", 1.0)

        return state.memo(f"local_rows/{id(self)}", build, owner=self)

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        d1 = state.pairwise(state.predict(u))
        m = self.comm_radius**2 - sqnorm(d1) - (self.barrier(state) - self.allowed_decrease(state))
        return torch.where(self.active(state), m, math.inf).unsqueeze(-1)

    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        dd = state.pairwise(direction)
        act = self.active(state)
        a = -(state.dt2 * state.dt2) * sqnorm(dd)
        b = (-2.0 * state.dt2) * dot(state.pair_diff, dd)
        c = self.allowed_decrease(state)
        zero = torch.zeros_like(a)
        return (
            torch.where(act, a, zero).unsqueeze(-1),
            torch.where(act, b, zero).unsqueeze(-1),
            torch.where(act, c, math.inf).unsqueeze(-1),
        )

    def cut_radius(self, reach: float, dt: float, rule: str) -> float | None:
        """No edge can be cut (the barrier is concave, and every maintained edge is within
        `neighbour_radius`): the sparse structure must hold every pair within it. `None`
        (no sparse form) for the critical-edge rule (every triangle) and the tangent rows."""
        if self.edges == "critical" or self.linearization == "tangent":
            return None
        return self.neighbour_radius

    def joint_search_radius(self, reach: float, dt: float) -> float | None:
        r"""Joint mode: the predicted graph (`joint_requirement`, radius at most `comm_radius`)
        gains an edge only between agents within $R_c + 2 \Delta t^2 \rho$ now (one step
        closes a pair by at most $\Delta t^2 \|\delta_i - \delta_j\| \le 2 \Delta t^2 \rho$), so
        the sparse pairs hold every pair within that radius: the requirement then reads
        the same graph as with every pair."""
        if not self.check_graph:
            return None
        return self.comm_radius + 2.0 * dt * dt * reach * (1 + CUT_MARGIN)

    def local_active(self, state: ShieldState) -> Tensor:
        """Sparse: `[B, N, k]` bool, the slot's edge is maintained this step (the spanning
        forest of the slots within `neighbour_radius`, or all of them with `edges="all"`)."""

        def build() -> Tensor:
            nb = state.neighbours
            present = nb.valid & (nb.dist2 <= self.neighbour_radius**2)
            if self.edges == "all":
                return present
            if self.edges == "mst":
                return spanning_forest_slots(nb.other, present, nb.dist2)
            raise RuntimeError(
                "ConnectivityBuilder(edges='critical') needs the dense pair index "
                "(pairs='dense'); use edges='mst'"
            )

        return state.memo(f"connectivity_local_active/{id(self)}", build, owner=self)

    def _local_geometry(self, state: ShieldState) -> tuple[Tensor, Tensor, Tensor]:
        def build():
            if state.sparse:
                h = self.comm_radius**2 - state.slot_dist2
                c = 0.25 * (self.eta * h.clamp_min(0.0))
                return state.slot_diff, c, self.local_active(state)
            d = state.slot_diff  # xi_i - xi_other, [B, N, N-1, 2]
            c = 0.25 * state.to_slots(self.allowed_decrease(state))
            act = state.to_slots(self.active(state))
            return d, c, act

        return state.memo(f"connectivity_local/{id(self)}", build, owner=self)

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
        """Largest `alpha' <= alpha` keeping the predicted graph connected, `[B]`.

        Applies where the graph on $\\xi_k$ is connected. If the graph on
        $\\xi_{k+1}(u_{stop} + \\alpha d)$ is disconnected, `alpha` is pulled back
        to the bottleneck of the edges present now: every current edge stays within
        $R_c$ on an interval $[0, t_{ij}]$ (a concave quadratic in alpha),
        and the graph of edges with $t_{ij} \\ge \\tau$ is connected for the
        largest such $\\tau$ -- exactly, no bisection.

        With a prediction `error` $E$ the predicted graph has radius $R_c - E$
        (`graph_radius`) where the current graph is connected at that radius (the stop
        action keeps the robust requirement), and $R_c$ elsewhere: there the robust
        requirement cannot be restored by pulling back, and the nominal one is kept.
        """
        if not self.check_graph or state.n_agents < 2:
            return alpha
        radius2 = self._pull_back_radius2(state)
        present, bad, dd = self._disconnects(state, direction, alpha, radius2)
        if torch.compiler.is_compiling():  # one branch-free graph
            return torch.where(bad, self._bottleneck(state, dd, present, alpha, radius2=radius2), alpha)
        idx = bad.nonzero().squeeze(-1)
        if idx.numel() == 0:
            return alpha
        # eager: the bottleneck only for the envs whose predicted graph disconnects
        r2 = radius2 if not isinstance(radius2, Tensor) else radius2[idx]
        sub = self._bottleneck(state, dd[idx], present[idx], alpha[idx], idx, radius2=r2)
        return alpha.index_copy(0, idx, sub)

    def _pull_back_radius2(self, state: ShieldState) -> Tensor | float:
        r"""The squared radius of `joint_requirement`'s predicted graph (`[B]` with an
        error, see there)."""
        if not self.error:
            return self.comm_radius**2

        def build() -> Tensor:
            r2 = self.graph_radius**2
            ok = graph_connected(state.pairs_to_matrix(state.pair_dist2 <= r2, False))
            return torch.where(ok, r2, self.comm_radius**2).to(state.dtype)

        return state.memo(f"pull_back_radius2/{id(self)}", build, owner=self)

    def _disconnects(
        self, state: ShieldState, direction: Tensor, alpha: Tensor, radius2: Tensor | float
    ):
        """`(present [B, P], bad [B], dd [B, P, 2])`: `bad` where the graph on
        $\\xi_k$ is connected and the predicted one at `alpha` (radius `sqrt(radius2)`) is not."""
        present = state.pair_dist2 <= self.neighbour_radius**2  # [B, P]
        now = state.memo(
            f"connected_now/{id(self)}",
            lambda: graph_connected(state.pairs_to_matrix(present, False)),
            owner=self,
        )
        dd = state.pairwise(direction)
        d1 = state.pair_diff + (state.dt2 * alpha).view(-1, 1, 1) * dd
        if isinstance(radius2, Tensor):
            radius2 = radius2.unsqueeze(-1)
        pred = graph_connected(state.pairs_to_matrix(sqnorm(d1) <= radius2, False))
        return present, now & ~pred, dd

    def requirement_holds(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """`[B]` bool: the predicted graph at `alpha` stays connected (no bottleneck), at
        `graph_radius`."""
        if not self.check_graph or state.n_agents < 2:
            return torch.ones(state.batch_size, dtype=torch.bool, device=state.device)
        return ~self._disconnects(state, direction, alpha, self.graph_radius**2)[1]

    def _bottleneck(
        self,
        state: ShieldState,
        dd: Tensor,
        present: Tensor,
        alpha: Tensor,
        idx=None,
        radius2: Tensor | float | None = None,
    ) -> Tensor:
        """`min(alpha, tau*)`: the largest `tau` whose current edges with `t_ij >= tau`
        connect the graph (`t_ij`: when edge `ij` leaves $R_c$ along the line)."""
        xi = state.pair_diff if idx is None else state.pair_diff[idx]
        d2 = state.pair_dist2 if idx is None else state.pair_dist2[idx]
        a = -(state.dt2 * state.dt2) * sqnorm(dd)
        b = (-2.0 * state.dt2) * dot(xi, dd)
        if radius2 is None:
            radius2 = self.comm_radius**2
        c = (radius2.unsqueeze(-1) if isinstance(radius2, Tensor) else radius2) - d2
        t = torch.where(present, first_crossing(a, b, c), -math.inf)  # [b, P]
        B, P = t.shape[0], t.shape[1]
        keep = present.unsqueeze(1) & (t.unsqueeze(1) >= t.unsqueeze(2))  # [b, cand, P]
        adj = state.pairs_to_matrix(keep.reshape(B * P, P), False)
        ok = graph_connected(adj).reshape(B, P) & present
        bottleneck = torch.where(ok, t, -math.inf).amax(-1).clamp(min=0.0)
        return torch.minimum(alpha, bottleneck * (1 - 1e-9))

    def extra_repr(self) -> str:
        return (
            f"comm_radius={self.comm_radius}, near_radius={self.near_radius}, edges={self.edges!r}, "
            f"triangle_rule={self.triangle_rule}, check_graph={self.check_graph}, "
            f"linearization={self.linearization!r}, chords={self.chords}, eta={self.eta}"
        )
