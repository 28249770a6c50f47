"""The one base class of every constraint builder (the state and the rows it uses live in
`state.py` and `rows.py`).

A constraint builder describes one family of discrete-time CBF conditions (paper eq. 3)

$$
m(u) \\;=\\; h(\\xi_{k+1}(u)) - (1 - \\eta)\\, h(\\xi_k) \\;\\ge\\; 0,
\\qquad \\xi_{k+1}(u) = \\xi_k + \\Delta t\\, v_k + \\Delta t^2 u ,
$$

for a batch of environments, in two ways:

1. `ConstraintBuilder.linearize` -- linear inequalities `G u <= h` for the QP,
   the first-order expansion of $m$ at the stop action
   $u_{stop} = -v/\\Delta t$ (where $\\xi_{k+1} = \\xi_k$), and
2. `ConstraintBuilder.margin` -- the *exact* condition $m(u)$ at any
   candidate `u`; the certificate (`safe_coverage.shield.certificate`) uses it
   to verify the QP's answer and to pull it back towards $u_{stop}$.

Everything is batched: no Python loops over environments or agents.

**Writing a new builder.** A builder is one small file. Say the UAVs must stay out of a
disc of radius `r` around a fixed no-fly centre `c` (one agent-level barrier per UAV,
$h(\\xi_i) = \\|\\xi_i - c\\|^2 - r^2$):

```python
import torch
from safe_coverage.shield.constraints import ConstraintBuilder, Rows

class NoFlyZone(ConstraintBuilder):
    name = "no_fly"
    coupling = "agent"          # rows involve one agent each ("pair" for i<j pairs)

    def __init__(self, center, radius, *, eta=0.5):
        super().__init__(eta=eta)
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float64))
        self.radius = float(radius)

    def _h(self, xi):                                  # [B, N, 2] -> [B, N, 1]
        return ((xi - self.center.to(xi)) ** 2).sum(-1, keepdim=True) - self.radius**2

    def linearize(self, state):
        # m(u) ~ eta h + dh/dxi . dt^2 (u - u_stop)  >= 0   <=>   g . u <= rhs
        e = state.xi - self.center.to(state.xi)        # [B, N, 2]
        g = (-2 * state.dt2 * e).unsqueeze(-2)         # [B, N, 1, 2]
        h = self.eta * self._h(state.xi) + (g * state.u_stop.unsqueeze(-2)).sum(-1)
        return Rows(g=g, h=h, mask=torch.ones_like(h, dtype=torch.bool), coupling="agent")

    def margin(self, state, u):                        # exact condition, [B, N, 1]
        return self._h(state.predict(u)) - (1 - self.eta) * self._h(state.xi)
```

That is all: `CBFShield([..., NoFlyZone((5, 5), 1.0)], ...)` now enforces it in both
modes, certified. Optional overrides: `quadratic` (the
coefficients of $m$ along a line, otherwise interpolated from three calls of
`margin` -- every $m$ that is quadratic in $\\xi_{k+1}$ or
$v_{k+1}$ is a quadratic in `u`), and, for pairwise builders whose $m$
is not convex in `u`, `local_margin` (the condition each
agent certifies on its own in decentralized mode; see
`ConnectivityBuilder`). What the shield asks of a builder at construction is declared
on the base class too: `reads_obstacles`, `supports_decentralized()` and
`check_dynamics(dynamics)`.

Layouts (`B` environments, `N` agents, `P = N(N-1)/2` pairs `i < j` in the
order of `PairIndex`):

- `coupling == "agent"`: rows `g [B, N, r, 2]` acting on `u_i`; margins `[B, N, c]`.
- `coupling == "pair"`: rows `g [B, P, r, 2]` acting on `u_i - u_j`; margins
  `[B, P, c]`.

Inactive rows carry `mask == False`; inactive margins are `+inf`.
"""

from __future__ import annotations

import math
from typing import ClassVar

import torch
from torch import Tensor, nn

from safe_coverage.shield._checks import check_positive
from safe_coverage.shield.dynamics import DoubleIntegrator

from .rows import Rows, clamp_tiny, dot, sqnorm, unit_rows
from .state import PairIndex, ShieldState

__all__ = [
    "ConstraintBuilder",
    "Rows",
    "ShieldState",
    "PairIndex",
    "check_eta",
    "check_positive",
    "first_crossing",
    "dot",
    "sqnorm",
    "clamp_tiny",
]


def first_crossing(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """First `alpha >= 0` where `q(alpha) = a alpha^2 + b alpha + c` turns negative.

    Elementwise and exact (closed form, the cancellation-free root formulas), never NaN
    for `c` finite or `+inf`: `+inf` where `q` stays non-negative on
    `[0, inf)`, `0` where `q(0) = c < 0` (or `c = 0` and `q` decreases).
    Since `q(0) >= 0`, `q >= 0` on `[0, first_crossing]`.
    """
    disc = b * b - 4.0 * a * c
    s = torch.sqrt(torch.clamp(torch.nan_to_num(disc, nan=0.0, posinf=0.0), min=0.0))
    inf = torch.full_like(c, math.inf)
    concave = a < 0
    # a < 0: exactly one root >= 0 (product c/a <= 0); both formulas cancellation-free.
    r_concave = torch.where(
        b >= 0, (b + s) / (-2.0 * torch.where(concave, a, -1.0)), 2.0 * c / (s - b)
    )
    # a >= 0, b < 0, disc >= 0: the smaller positive root.
    r_convex = 2.0 * c / (s - b)
    out = torch.where(concave, r_concave, torch.where((b < 0) & (disc >= 0), r_convex, inf))
    out = torch.where(c < 0, torch.zeros_like(c), out)
    return torch.where(torch.isnan(out), torch.zeros_like(c), out).clamp_min(0.0)


def check_eta(owner: str, eta: float) -> float:
    """Validate a CBF rate $\\eta \\in (0, 1]$ and return it as `float`."""
    if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta):
        raise ValueError(f"{owner}.eta={eta!r}: must be a number in (0, 1]")
    if not 0.0 < eta <= 1.0:
        raise ValueError(f"{owner}.eta={eta!r}: must be in (0, 1] (paper eq. 3)")
    return float(eta)


class ConstraintBuilder(nn.Module):
    """Base class of a family of discrete-time CBF conditions (see the module docstring).

    Subclasses set `name` and `coupling` and implement `linearize` and
    `margin`. Tensors a builder owns are registered buffers (they move with
    `.to(device)`).

    Keyword Args:
        eta: the CBF rate $\\eta \\in (0, 1]$ of eq. (3) (`1` lets the barrier
            reach 0 in one step; smaller values approach the boundary geometrically).
    """

    #: Registry-style name, used in error messages and per-builder diagnostics.
    name: ClassVar[str] = "constraint"
    #: `"agent"`: each condition involves one agent; `"pair"`: a pair `i < j`.
    coupling: ClassVar[str] = "agent"
    #: Whether the exact margin is convex in `u` (then the linearisation at the stop
    #: action is conservative, and, for pairwise builders, splitting each linear row in
    #: halves is a valid decentralized certificate).
    convex: ClassVar[bool] = False
    #: Whether the condition is a barrier with rate eta (False for plain bounds).
    uses_eta: ClassVar[bool] = True
    #: Whether the builder reads `state.obstacles` (then the shield reads its obstacle key).
    reads_obstacles: ClassVar[bool] = False
    #: What a bounded model error perturbs in the builder's condition (`CBFShield(disturbance=...)`,
    #: docs/shield.md "Robust margins"): `"pair"` (it reads $\xi_i - \xi_j$), `"agent"`
    #: ($\xi_i$), `"velocity"` ($v_{k+1}$), `"none"` (the input itself); `None`: the builder
    #: has no robust form, and a shield with a disturbance refuses it.
    disturbed: ClassVar[str | None] = None

    def __init__(self, *, eta: float = 0.5) -> None:
        super().__init__()
        self.eta = check_eta(type(self).__name__, eta) if self.uses_eta else 1.0
        #: The bound on the error of the prediction the condition reads ($\xi_i - \xi_j$,
        #: $\xi_i$ or $v_{k+1}$, per `disturbed`); `0`: the exact model. Set by the shield.
        self.error = 0.0

    def set_error(self, error: float) -> None:
        """Make the condition robust to a prediction error of norm `<= error` (see `tightening`)."""
        self.error = check_positive(type(self).__name__, "error", error, allow_zero=True)

    # --- the two things a builder must provide ----------------------------------------------
    def linearize(self, state: ShieldState) -> Rows:
        """Linear rows `g . u <= h` (expansion of `margin` at `state.u_stop`)."""
        raise NotImplementedError(f"{type(self).__name__} must implement linearize(state)")

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        """Exact condition values at `u [B, N, 2]`: `[B, N, c]` or `[B, P, c]`, `+inf` inactive."""
        raise NotImplementedError(f"{type(self).__name__} must implement margin(state, u)")

    def rows(self, state: ShieldState) -> Rows:
        """`linearize`, computed once per step (memoised on `state`)."""
        return state.memo(f"rows/{id(self)}", lambda: self.linearize(state), owner=self)

    def stop_rows(self, state: ShieldState) -> Rows:
        """The rows in stop-action form (memoised): `g . delta <= h` with `delta = u - u_stop`.

        Agent rows act on `delta_i`, pair rows on `delta_i - delta_j`; `h` is the
        slack at the stop action. Default: from `rows`. The built-in builders
        compute this form directly and derive `linearize` from it.
        """

        def build() -> Rows:
            rows = self.rows(state)
            du = state.u_stop if rows.coupling == "agent" else state.pairwise(state.u_stop)
            h = rows.h - dot(rows.g, du.unsqueeze(-2))
            return Rows(rows.g, h, rows.mask, rows.coupling, rows.norm)

        return state.memo(f"stop_rows/{id(self)}", build, owner=self)

    def joint_rows(self, state: ShieldState) -> Rows:
        """`stop_rows` normalised for the joint QP (memoised).

        Agent rows get `||g|| = 1`, pair rows `||g|| = 1/sqrt(2)` (unit norm over the
        joint input `(delta_i, delta_j)`); `h` is scaled alike.
        """

        def build() -> Rows:
            rows = self.stop_rows(state)
            scale = 1.0 if rows.coupling == "agent" else 1.0 / math.sqrt(2.0)
            g, h = unit_rows(rows.g, rows.h, rows.norm, scale)
            return Rows(g, h, rows.mask, rows.coupling, scale)

        return state.memo(f"joint_rows/{id(self)}", build, owner=self)

    @staticmethod
    def u_form(state: ShieldState, rows: Rows) -> Rows:
        """Stop-action-form rows (`stop_rows`) as rows `g . u <= h` in `u`."""
        du = state.u_stop if rows.coupling == "agent" else state.pairwise(state.u_stop)
        h = rows.h + dot(rows.g, du.unsqueeze(-2))
        return Rows(rows.g, h, rows.mask, rows.coupling, rows.norm)

    # --- what the shield asks of a builder at construction ----------------------------------
    def supports_decentralized(self) -> bool:
        """Whether decentralized mode can certify this builder agent by agent.

        True for agent rows, for convex pairwise rows (split in halves, shared
        responsibility) and for pairwise builders that implement `local_margin`.
        """
        return (
            self.coupling != "pair"
            or self.convex
            or type(self).local_margin is not ConstraintBuilder.local_margin
        )

    def check_dynamics(self, dynamics: DoubleIntegrator) -> str | None:
        """Why the barrier's guarantee does not hold with `dynamics`, or `None` (default).

        The shield warns with the text once, at construction (the connectivity builder
        checks Lemma 2's speed bound here).
        """
        return None

    # --- robust margins (a bounded model error) ---------------------------------------------
    def tightening(self, state: ShieldState) -> Tensor | None:
        """How much the exact condition is tightened so it holds for every prediction error
        of norm `<= error`, shaped like `quadratic`'s `c` (`>= 0`; `0` where inactive), or
        `None` without an error (default).

        The robust condition is `margin(state, u) - tightening(state) >= 0`: the shift
        depends on the state only, so the condition stays a quadratic along any line.
        `stop_rows` / `local_rows` already carry it.
        """
        return None

    def local_tightening(self, state: ShieldState) -> Tensor | None:
        """`tightening` of `local_margin`, shaped like `local_quadratic`'s `c`.

        Default: agent builders' `tightening`; a pairwise builder with a robust form
        overrides it."""
        return self.tightening(state) if self.coupling == "agent" else None

    # --- optional -------------------------------------------------------------------------
    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Coefficients of $m(u_{stop} + \\alpha\\, d) = a\\alpha^2 + b\\alpha + c$.

        Args:
            state: the step's state.
            direction: `d`, `[B, N, 2]`.

        Returns:
            `(a, b, c)`, each shaped like `margin`'s output; inactive entries are
            `(0, 0, +inf)`. The default interpolates three calls of `margin`
            (exact for conditions quadratic in `u`); builders override it analytically.
        """
        m0 = self.margin(state, state.u_stop)
        mh = self.margin(state, state.u_stop + 0.5 * direction)
        m1 = self.margin(state, state.u_stop + direction)
        inactive = torch.isinf(m0)
        a = 2 * m1 - 4 * mh + 2 * m0
        b = 4 * mh - m1 - 3 * m0
        zero = torch.zeros_like(m0)
        return torch.where(inactive, zero, a), torch.where(inactive, zero, b), m0

    def joint_requirement(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """Joint mode only: the largest `alpha' <= alpha` `[B]` at which a global
        requirement beyond the per-row conditions holds along `u_stop + alpha' d`
        (e.g. graph connectivity). Default: no extra requirement, returns `alpha`."""
        return alpha

    def requirement_holds(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """Joint mode: `[B]` bool, `joint_requirement` holds at `alpha` itself.

        Default: `joint_requirement(...) >= alpha`; builders override it when the check
        is cheaper than the largest admissible `alpha` (the shield's pass-through test).
        """
        return self.joint_requirement(state, direction, alpha) >= alpha

    def reach(self, state: ShieldState) -> Tensor | float | None:
        """Bound on `||u_i - u_stop_i||` that every point satisfying this builder's rows obeys.

        Returns `[B, N]`, a float, or `None` (the rows do not bound it: default). The
        shield passes the smallest bound of its builders to the others as
        `ShieldState.reach`; a builder may use it to make its rows conservative
        only where the QP can reach (the connectivity builder's chord fan). It must hold
        for *any* point satisfying the rows, as the QP's answer is only known to satisfy
        the rows.
        """
        return None

    def bounds_reach(self) -> bool:
        """Whether the builder bounds `||u_i - u_stop_i||` (`reach`), which the sparse pair
        structure's cut radii need (`VelocityLimit`, `InputBound`)."""
        return type(self).reach is not ConstraintBuilder.reach

    def cut_radius(self, reach: float, dt: float, rule: str) -> float | None:
        r"""The sparse pair structure's radius for this builder (docs/shield.md, "Which pairs
        the shield keeps"): its rows for pairs (agent-obstacle pairs) farther apart on
        $\xi$ are left out this step.

        Args:
            reach: $\rho$, a bound on `||u_i - u_stop_i||` over the admissible actions.
            dt: the control period [s].
            rule: `"exact"` (no admissible action can make the row active: the same QP
                answer and certificate verdict) or `"one_step"` (one step cannot bring the
                pair into contact).

        Returns:
            The radius [m] (`inf`: every pair), or `None`: the builder has no sparse form
            (pairwise builders: refused with sparse pairs; agent builders: not cut).
        """
        return None

    def joint_search_radius(self, reach: float, dt: float) -> float | None:
        r"""Joint mode with sparse pairs: the radius within which the builder's
        `joint_requirement` reads pairs (beyond `cut_radius`, which covers its rows), or
        `None` (default: no requirement beyond the rows)."""
        return None

    def local_margin(self, state: ShieldState, u: Tensor) -> Tensor:
        """Decentralized certificate of agent `i`, `[B, N, c]` (depends on `u_i` only).

        Agent builders: their `margin`. Convex pairwise builders: the linear rows
        split in halves (shared responsibility), each of which is sufficient for the
        exact pairwise condition once both agents satisfy theirs. Non-convex pairwise
        builders must override this.
        """
        if self.coupling == "agent":
            return self.margin(state, u)
        if not self.convex:
            raise NotImplementedError(
                f"{type(self).__name__} is a non-convex pairwise builder: it must implement "
                "local_margin(state, u) for decentralized mode"
            )
        g, slack, mask = self._local_split(state, 0.5, unit=False)
        val = slack - dot(g, (u - state.u_stop).unsqueeze(-2))
        return torch.where(mask, val, torch.full_like(val, math.inf))

    def local_quadratic(
        self, state: ShieldState, direction: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Coefficients of `local_margin` along `u_stop + alpha * direction`."""
        if self.coupling == "agent":
            return self.quadratic(state, direction)
        if type(self).local_margin is not ConstraintBuilder.local_margin:
            m0 = self.local_margin(state, state.u_stop)
            mh = self.local_margin(state, state.u_stop + 0.5 * direction)
            m1 = self.local_margin(state, state.u_stop + direction)
            inactive = torch.isinf(m0)
            zero = torch.zeros_like(m0)
            a = torch.where(inactive, zero, 2 * m1 - 4 * mh + 2 * m0)
            b = torch.where(inactive, zero, 4 * mh - m1 - 3 * m0)
            return a, b, m0
        g, slack, mask = self._local_split(state, 0.5, unit=False)
        b = -dot(g, direction.unsqueeze(-2))
        inf = torch.full_like(slack, math.inf)
        zero = torch.zeros_like(slack)
        return zero, torch.where(mask, b, zero), torch.where(mask, slack, inf)

    # --- derived: the rows each agent takes in decentralized mode ----------------------------
    def local_rows(self, state: ShieldState, share: float = 0.5) -> Rows:
        """Per-agent unit rows in stop-action form `g . (u_i - u_stop_i) <= h` (memoised).

        Returns:
            `Rows` with `g [B, N, r', 2]` (`||g|| = 1`), `h` and `mask`
            `[B, N, r']`, `coupling="agent"` (unpacks as `g, h, mask`). Agent rows
            are passed through; a pair row `g . (d_i - d_j) <= s` becomes
            `g . d_i <= s/2` for `i` and `-g . d_j <= s/2` for `j` (each takes
            half the required change; together they imply the pair row).
        """
        return self._local_split(state, share, unit=True)

    def _local_split(self, state: ShieldState, share: float, unit: bool) -> Rows:
        """`local_rows`; `unit=False` keeps the builder's scale (barrier units)."""

        def build() -> Rows:
            rows = self.stop_rows(state)
            if rows.coupling == "agent":
                if not unit:
                    return rows
                g, h = unit_rows(rows.g, rows.h, rows.norm)
                return Rows(g, h, rows.mask, "agent", 1.0)
            pairs = state.pairs
            B, N = rows.h.shape[0], state.n_agents
            sign = pairs.slot_sign.to(rows.g.dtype).reshape(1, N, N - 1, 1)
            norm = rows.norm
            if not unit:
                scale = sign.unsqueeze(-1)
                h = share * state.to_slots(rows.h)
                norm_out = None if norm is None else norm
            else:
                if norm is None:
                    inv = torch.rsqrt(clamp_tiny(sqnorm(rows.g)))
                elif isinstance(norm, Tensor):
                    inv = (1.0 / clamp_tiny(norm)).expand_as(rows.h)
                else:
                    inv = torch.full_like(rows.h, 1.0 / norm)
                inv = state.to_slots(inv)  # [B, N, N-1, r]
                scale = (sign * inv).unsqueeze(-1)
                h = state.to_slots(rows.h) * (share * inv)
                norm_out = 1.0
            g = state.to_slots(rows.g) * scale  # [B, N, N-1, r, 2]
            m = state.to_slots(rows.mask)
            if isinstance(norm_out, Tensor):
                norm_out = state.to_slots(norm_out.expand_as(rows.h)).reshape(B, N, -1)
            return Rows(
                g.reshape(B, N, -1, 2), h.reshape(B, N, -1), m.reshape(B, N, -1), "agent", norm_out
            )

        return state.memo(f"local_split/{id(self)}/{share}/{unit}", build, owner=self)

    def extra_repr(self) -> str:
        return f"eta={self.eta}" if self.uses_eta else ""
