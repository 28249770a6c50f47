r"""Stage 1 of the shield, **build**: the nominal check and the QP rows (pure, no solver).

For a batch of states and nominal actions $\tilde u$ the stage

1. evaluates every builder's exact condition along the segment from the stop action
   $u_{stop} = -v / \Delta t$ to the nominal (`certificate.stack_quadratics`): a
   condition already below $-$`unsafe_tol` at the stop action marks the state
   *unsafe*; a nominal that satisfies every condition (and, in joint mode, every joint
   requirement) *passes* unchanged;
2. stacks the builders' linear rows, linearised at the stop action, in stop-action
   form over $d = u - u_{stop}$, unit norm over the QP's input:

   $$
   g_r \cdot (d_{a_r} + s_r\, d_{b_r}) \le s_r^{slack},
   $$

   where a pair row acts on $d_i - d_j$ ($a_r = i$, $b_r = j$, $s_r = -1$) and an agent
   row on $d_i$ ($s_r = 0$); the slack is clamped at 0 (the stop action stays feasible)
   and tightened by `qp_tightening`, inactive rows sit at $+10^{300}$;
3. prunes, exactly, the rows that cannot be active at the optimum: the optimum lies in
   the ball around the nominal through the feasible point
   $u_{stop} + \hat\alpha (\tilde u - u_{stop})$ of the ratio test, and a row that holds
   on that whole ball is redundant.

The QP itself, over the `Q` problems (`B` joint, `B N` decentralized), is
$\min_d \|d - \tilde d\|^2$ s.t. the rows: stage 2 (`solve`) solves it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_coverage.shield import certificate as cert
from safe_coverage.shield.constraints.base import ConstraintBuilder
from safe_coverage.shield.constraints.neighbours import Neighbours, check_pairs
from safe_coverage.shield.constraints.rows import Rows, dot, sqnorm, unit_rows
from safe_coverage.shield.constraints.state import PairIndex, PairList, ShieldState
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.qp import QPProblem

__all__ = [
    "INACTIVE",
    "NOMINAL_SCALE",
    "Screen",
    "Problems",
    "Built",
    "BuildStage",
    "row_values",
    "row_values_compact",
    "dense_rows",
]

#: Slack of an inactive row: never violated, never kept (the computing dtype is float64).
INACTIVE = 1e300

#: A nominal is scaled into the disc of this many input-bound radii (`BuildStage.scale_nominal`).
NOMINAL_SCALE = 16.0


@dataclass
class Screen:
    """What the nominal check found (shapes `[B]` joint, `[B, N]` decentralized).

    Attributes:
        nominal: `[B, N, 2]` the nominal in the computing dtype, the stop action where
            an entry is not finite.
        nominal_ok: `[B, N]` the agent's nominal is finite.
        unsafe: the state already violates a barrier (or is not finite).
        passed: the nominal is executed unchanged.
        need: neither passed nor unsafe: the QP's answer is certified here.
    """

    nominal: Tensor
    nominal_ok: Tensor
    unsafe: Tensor
    passed: Tensor
    need: Tensor


@dataclass
class Problems:
    r"""The projection QPs over the `Q` problems in compact rows (see the module docstring).

    Attributes:
        nominal: `[Q, n, 2]` the nominal (`n = N` joint, `1` decentralized).
        stop: `[Q, n, 2]` the stop action.
        g: `[Q, m, 2]` unit rows over $d = u - u_{stop}$.
        s: `[Q, m]` their tightened slack (`INACTIVE` where the row is inactive).
        keep: `[Q, m]` rows that can be active at the optimum.
        work: `[Q, m]` kept rows the nominal violates (a subset of `keep`).
        need: `[Q]` problems to solve (the nominal violates a row, the state is safe).
        ia, ib, sb: `[m]` the row layout $a_r, b_r, s_r$.
    """

    nominal: Tensor
    stop: Tensor
    g: Tensor
    s: Tensor
    keep: Tensor
    work: Tensor
    need: Tensor
    ia: Tensor
    ib: Tensor
    sb: Tensor

    def dense(self) -> Tensor:
        """The rows as a dense `G [Q, m, 2n]` over the joint input."""
        Q, m = self.s.shape
        ia, ib, sb = (t.expand(Q, m) for t in (self.ia, self.ib, self.sb))
        return dense_rows(self.g, ia, ib, sb, self.nominal.shape[1])


@dataclass
class Built:
    """The build stage's output: the nominal check and the QP data."""

    screen: Screen
    problems: Problems


def row_values(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, z: Tensor) -> Tensor:
    r"""Row values $g_r \cdot (z_{a_r} + s_r z_{b_r})$, `[Q, m]`, for `z [Q, n, 2]`."""
    if z.shape[1] == 1:  # per-agent problems: every row acts on the one agent
        return dot(g, z)
    zz = z.index_select(1, ia) + sb.unsqueeze(-1) * z.index_select(1, ib)
    return dot(g, zz)


def row_values_compact(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, z: Tensor) -> Tensor:
    """`row_values` with per-problem layouts `ia, ib, sb [q, m]`."""
    if z.shape[1] == 1:
        return dot(g, z)
    zi = z.gather(1, ia.unsqueeze(-1).expand(-1, -1, 2))
    zj = z.gather(1, ib.unsqueeze(-1).expand(-1, -1, 2))
    return dot(g, zi + sb.unsqueeze(-1) * zj)


def dense_rows(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, n_agents: int) -> Tensor:
    """Dense `G [Q, m, 2N]` from compact rows (`ia, ib, sb` are `[Q, m]` here)."""
    Q, m = g.shape[:2]
    if n_agents == 1:
        return g
    G = g.new_zeros(Q, m, n_agents, 2)
    G.scatter_(2, ia.view(Q, m, 1, 1).expand(Q, m, 1, 2), g.unsqueeze(2))
    G.scatter_add_(2, ib.view(Q, m, 1, 1).expand(Q, m, 1, 2), (sb.unsqueeze(-1) * g).unsqueeze(2))
    return G.reshape(Q, m, 2 * n_agents)


def _cat(parts: list[Tensor], dim: int) -> Tensor:
    return torch.cat(parts, dim) if len(parts) > 1 else parts[0]


class BuildStage:
    """The build stage of one shield (see the module docstring).

    Args:
        builders: the shield's constraint builders (read at every call).
        dynamics: the prediction model.

    Keyword Args:
        local: decentralized mode (one 2-variable problem per agent, pair rows split
            in halves) instead of joint (one problem per environment).
        qp_tightening: rows are tightened by this much (in units of `u`, at most half
            their slack).
        dtype: the computing dtype.
        robust: the builders carry robust margins (`CBFShield(disturbance=...)`): a row's
            slack may be negative (the stop action does not meet the robust condition in
            the band next to a barrier) and is kept so, and such a problem keeps every row.
        pairs: the pair structure (`constraints.neighbours.PAIR_RULES`): `"dense"` (every
            pair, the `PairIndex` handed to `state`), `"exact"` / `"one_step"` (the sparse
            `Neighbours` of each step: the slots in decentralized mode, the `PairList` of
            the slots in joint mode), `"auto"` (`resolve_pairs`).
        n_agents: the team size `"auto"` resolves with, and the options are checked
            against (`check_pairs`); `None`: `"auto"` means `"dense"`.
    """

    def __init__(
        self,
        builders: Sequence[ConstraintBuilder],
        dynamics: DoubleIntegrator,
        *,
        local: bool,
        qp_tightening: float,
        dtype: torch.dtype,
        robust: bool = False,
        pairs: str = "dense",
        n_agents: int | None = None,
    ) -> None:
        self.builders = builders
        self.dynamics = dynamics
        self.local = local
        self.qp_tightening = qp_tightening
        self.dtype = dtype
        self.robust = robust
        mode = "decentralized" if local else "joint"
        if n_agents is None:
            rule = "dense" if pairs == "auto" else pairs
            if rule != "dense":
                rule = check_pairs(rule, list(builders), 0, mode)
        else:
            rule = check_pairs(pairs, list(builders), n_agents, mode)
        #: The resolved pair rule: `"dense"`, `"exact"` or `"one_step"`.
        self.pairs = rule
        self._layouts: dict[tuple, tuple[Tensor, Tensor, Tensor]] = {}

    # --- the state -----------------------------------------------------------------------
    def state(
        self,
        x: Tensor,
        v: Tensor,
        obs: Tensor,
        pairs: PairIndex | None,
        nominal: Tensor | None = None,
    ) -> ShieldState:
        r"""The `ShieldState` of flat inputs `[B, N, 2]` (non-finite envs zeroed and flagged
        in `cache["finite_state"]`), with the builders' tightest `reach`. With sparse pairs
        `pairs` is not read (`None` will do): the step's `Neighbours` come from a radius
        search on $\xi$ with the builders' cut radii for the reach bound
        $\rho = \max_i \text{reach}_i$."""
        B = x.shape[0]
        finite = torch.isfinite(x.reshape(B, -1).sum(-1) + v.reshape(B, -1).sum(-1))
        if torch.compiler.is_compiling() or not bool(finite.all()):
            x = torch.where(finite.view(B, 1, 1), x, torch.zeros_like(x))
            v = torch.where(finite.view(B, 1, 1), v, torch.zeros_like(v))
        sparse = self.pairs != "dense"
        state = ShieldState(
            x,
            v,
            obs,
            self.dynamics,
            nominal=nominal,
            pairs=None if sparse else pairs,
            sparse=sparse,
        )
        state.cache["finite_state"] = finite
        state.reach = self.reach(state)
        if sparse:
            reach = state.reach
            rho = float(reach.amax()) if isinstance(reach, Tensor) and reach.numel() else reach
            rho = float(rho) if rho is not None and math.isfinite(float(rho)) else math.inf
            if not math.isfinite(rho):
                raise ValueError(
                    f"BuildStage(pairs={self.pairs!r}): the builders' reach bound is not finite "
                    "(a VelocityLimit or InputBound is needed for the cut radii)"
                )
            state.neighbours = Neighbours.search(
                state.xi, obs, self.builders, self.pairs, rho, self.dynamics.dt, joint=not self.local
            )
            if not self.local:  # joint rows on the pairs of the slots (docs/shield.md)
                state.pairs = PairList.from_neighbours(state.neighbours)
        return state

    def reach(self, state: ShieldState) -> Tensor | float | None:
        """The smallest `ConstraintBuilder.reach` of the builders (`None`: unbounded)."""
        best: Tensor | float | None = None
        for builder in self.builders:
            r = builder.reach(state)
            if r is None:
                continue
            if best is None:
                best = r
            elif isinstance(best, Tensor):
                best = torch.minimum(best, r) if isinstance(r, Tensor) else best.clamp(max=float(r))
            else:
                best = r.clamp(max=float(best)) if isinstance(r, Tensor) else min(best, float(r))
        return best

    # --- the stage -------------------------------------------------------------------------
    def __call__(self, state: ShieldState, u_raw: Tensor, unsafe_tol: float) -> Built:
        """The nominal check, the pass-through, and the normalised, pruned QP rows.

        Args:
            state: the step's state.
            u_raw: `[B, N, 2]` the nominal action (any float dtype, maybe non-finite).
            unsafe_tol: a condition below `-unsafe_tol` at the stop action marks the
                state unsafe (barrier units).
        """
        B, N = state.batch_size, state.n_agents
        builders = list(self.builders)
        local = self.local
        u_in = u_raw.to(self.dtype)
        nom_ok = torch.isfinite(u_in[..., 0]) & torch.isfinite(u_in[..., 1])  # [B, N]
        u_stop = state.u_stop
        u_nom = self.scale_nominal(state, torch.where(nom_ok.unsqueeze(-1), u_in, u_stop))
        state.nominal = u_nom
        d_nom = u_nom - u_stop
        a, b, c = cert.stack_quadratics(builders, state, d_nom, local=local)
        finite = state.cache["finite_state"]
        if local:
            finite = finite.unsqueeze(-1)
        if c.shape[-1]:
            unsafe = (c.amin(-1) < -unsafe_tol) | ~finite
            c_pass, _ = cert.robust_constants(
                c, cert.stack_tightenings(builders, state, local=local) if self.robust else None
            )
            ok = (a + b + c_pass).amin(-1) >= 0
        else:
            unsafe, ok = ~finite, torch.ones_like(finite)
        if local:
            passed = ok & ~unsafe & nom_ok
        else:
            ones = torch.ones(B, dtype=state.dtype, device=state.device)
            ok = ok & cert.requirement_holds(builders, state, d_nom, ones)
            passed = ok & ~unsafe & nom_ok.all(-1)
        need = ~passed & ~unsafe
        g, slack, mask, ia, ib, sb = self.rows(state)
        s = self.tighten(slack, mask)
        n = 1 if local else N
        q_nom, q_stop = u_nom.reshape(-1, n, 2), u_stop.reshape(-1, n, 2)
        d = q_nom - q_stop
        gd = row_values(g, ia, ib, sb, d)  # [Q, m]
        if gd.shape[-1]:
            # ratio test: u_stop + a d is feasible for a <= s / gd (rows with gd > 0);
            # ratio < 1 exactly where the nominal violates a row
            ratio = (s + 1e-200) / gd.clamp_min(1e-300)
            viol = ratio < 1.0
            a_min = ratio.amin(-1)
            q_need = need.reshape(-1) & (a_min < 1.0)
            a_hat = a_min.clamp(0.0, 1.0)
        else:
            viol = torch.zeros_like(gd, dtype=torch.bool)
            a_hat = torch.ones_like(d[:, 0, 0])
            q_need = torch.zeros_like(need.reshape(-1))
        # the optimum lies in the ball around the nominal through the feasible point
        # u_stop + a_hat d: a row that holds on the whole ball is redundant (the rows the
        # nominal violates are kept: viol is a subset of keep)
        radius = (1.0 - a_hat) * sqnorm(d).sum(-1).sqrt()
        keep = gd + radius.unsqueeze(-1) > s
        if self.robust:  # stop action infeasible: the ball argument fails, keep every row
            keep = keep | ((s < 0).any(-1, keepdim=True) & (s < INACTIVE))
        return Built(
            Screen(u_nom, nom_ok, unsafe, passed, need),
            Problems(q_nom, q_stop, g, s, keep, viol, q_need, ia, ib, sb),
        )

    def scale_nominal(self, state: ShieldState, u: Tensor) -> Tensor:
        r"""The nominal `u [B, N, 2]` (finite) scaled, per agent, into the disc of radius
        `NOMINAL_SCALE` times the input bound's radius, direction kept:

        $$
        \tilde u \leftarrow \tilde u\, \min\Big(1,
            \frac{K \max(u_{max}, \|u_{stop}\|)}{\|\tilde u\|}\Big) .
        $$

        A nominal inside the disc is unchanged (every pass-through and every QP answer
        of such a nominal is exact); one outside is infeasible anyway (the input bound is
        one of the QP's rows) and keeps its direction, so a huge finite nominal
        ($10^{9}$ .. $10^{300}$) no longer swamps the solvers' tolerances. The norm is
        `hypot` (no overflow)."""
        r = torch.hypot(state.u_stop[..., 0], state.u_stop[..., 1]).clamp_min(self.dynamics.u_max)
        norm = torch.hypot(u[..., 0], u[..., 1])
        factor = (NOMINAL_SCALE * r / norm.clamp_min(1e-300)).clamp_max(1.0)
        return u * factor.unsqueeze(-1)

    def tighten(self, slack: Tensor, mask: Tensor) -> Tensor:
        """Slack of unit rows clamped at 0 (rounding-level negative slack: the stop action
        stays feasible), tightened by `qp_tightening` (at most half), inactive rows at
        `INACTIVE`. With robust margins a negative slack is kept (the QP must move away
        from the barrier) and tightened by `qp_tightening`."""
        if self.robust:
            s = slack - (0.5 * slack.abs()).clamp_max(self.qp_tightening)
            return torch.where(mask, s, INACTIVE)
        s = slack.clamp_min(0.0)
        s = s - (0.5 * s).clamp_max(self.qp_tightening)
        return torch.where(mask, s, INACTIVE)

    def qp(self, state: ShieldState, u: Tensor) -> QPProblem:
        """The full projection QP of the nominal `u [B, N, 2]` (finite), before pruning."""
        B, N = state.batch_size, state.n_agents
        u = self.scale_nominal(state, u)
        state.nominal = u
        g, slack, valid, ia, ib, sb = self.rows(state)
        if self.local:
            u_nom, u_stop, n = u.reshape(B * N, 1, 2), state.u_stop.reshape(B * N, 1, 2), 1
        else:
            u_nom, u_stop, n = u, state.u_stop, N
        s = self.tighten(slack, valid)
        h = s + row_values(g, ia, ib, sb, u_stop)
        Q, m = s.shape
        G = dense_rows(g, ia.expand(Q, m), ib.expand(Q, m), sb.expand(Q, m), n)
        return QPProblem.projection(
            u_nom.reshape(Q, 2 * n), G, torch.where(valid, h, torch.ones_like(h)), valid
        )

    # --- the rows ---------------------------------------------------------------------------
    def rows(self, state: ShieldState):
        """Every builder's unit rows in compact form, `(g, slack, mask, ia, ib, sb)`:
        `g [Q, m, 2]`, `slack, mask [Q, m]`, the layout `[m]` (see the module docstring)."""
        return self._local_rows(state) if self.local else self._joint_rows(state)

    def _joint_rows(self, state: ShieldState):
        """The rows over the joint input (pair rows `||g|| = 1/sqrt(2)` per agent)."""
        B = state.batch_size
        gs, hs, ms, parts = [], [], [], []
        for builder in self.builders:
            rows = builder.joint_rows(state)
            parts.append((rows.coupling, rows.g.shape[1], rows.g.shape[2]))
            gs.append(rows.g.reshape(B, -1, 2))
            hs.append(rows.h.reshape(B, -1))
            ms.append(rows.mask.reshape(B, -1))
        ia, ib, sb = self._layout(state, parts)
        if not gs:
            z = state.xi.new_zeros(B, 0)
            return state.xi.new_zeros(B, 0, 2), z, z.bool(), ia, ib, sb
        return _cat(gs, 1), _cat(hs, 1), _cat(ms, 1), ia, ib, sb

    def _local_rows(self, state: ShieldState):
        """Per-agent unit rows `g . (u_i - u_stop_i) <= h`, one problem per agent."""
        B, N = state.batch_size, state.n_agents
        parts = []
        for builder in self.builders:
            rows = builder.local_rows(state)
            if isinstance(rows, Rows):
                g, h, mask, norm = rows.g, rows.h, rows.mask, rows.norm
            else:  # a user override returning (g, h, mask)
                (g, h, mask), norm = rows, None
            g, h = unit_rows(g, h, norm)
            parts.append((g, h, mask))
        if parts:
            g, h, mask = (_cat([p[k] for p in parts], 2) for k in range(3))
        else:
            h = state.xi.new_zeros(B, N, 0)
            g, mask = state.xi.new_zeros(B, N, 0, 2), h.bool()
        m = h.shape[-1]
        zero = torch.zeros(m, dtype=torch.long, device=state.device)
        return (
            g.reshape(B * N, m, 2),
            h.reshape(B * N, m),
            mask.reshape(B * N, m),
            zero,
            zero,
            state.xi.new_zeros(m),
        )

    def _layout(self, state: ShieldState, parts: list[tuple[str, int, int]]):
        """Row layout `(ia, ib, sb)` of the joint rows, built once per shape.

        `parts`: per builder `(coupling, n_entities, rows_per_entity)`.
        """
        key = (tuple(parts), str(state.device), state.dtype)
        # compiled: constants of the graph (no cache, whose mutation would force a recompile);
        # sparse pairs: the pair list changes every step (no cache)
        cache = not torch.compiler.is_compiling() and not state.sparse
        lay = self._layouts.get(key) if cache else None
        if lay is None:
            dev, dt = state.device, state.dtype
            ia, ib, sb = [], [], []
            for coupling, count, r in parts:
                if coupling == "pair":
                    ia.append(state.pairs.i.repeat_interleave(r))
                    ib.append(state.pairs.j.repeat_interleave(r))
                    sb.append(torch.full((count * r,), -1.0, dtype=dt, device=dev))
                else:
                    agent = torch.arange(count, device=dev).repeat_interleave(r)
                    ia.append(agent)
                    ib.append(agent)
                    sb.append(torch.zeros(count * r, dtype=dt, device=dev))
            if parts:
                lay = (torch.cat(ia), torch.cat(ib), torch.cat(sb))
            else:
                e = torch.zeros(0, dtype=torch.long, device=dev)
                lay = (e, e, torch.zeros(0, dtype=dt, device=dev))
            if cache:
                self._layouts[key] = lay
        return lay


def unsafe_tolerance(unsafe_tol: float | None, *dtypes: torch.dtype) -> float:
    """The tolerance of the unsafe test: `unsafe_tol`, else `1e-9` for a float64 state and
    `1e-4` for lower precision (barrier units, m^2)."""
    if unsafe_tol is not None:
        return unsafe_tol
    return 1e-4 if any(d != torch.float64 for d in dtypes) else 1e-9
