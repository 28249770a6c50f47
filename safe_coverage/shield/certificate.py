"""Exact check of the discrete-time CBF conditions and the line search back to safety.

The QP (`safe_coverage.shield.transform`) works on rows linearised at the stop
action $u_{stop} = -v / \\Delta t$. Its answer $u_{qp}$ may violate an exact
condition: the connectivity barrier is concave in `u` (its linearisation is not
conservative), a backend has a tolerance, or the QP may be reported infeasible or
unsolved. The certificate evaluates every exact condition along the segment

$$
u(\\alpha) = u_{stop} + \\alpha\\,(u_{qp} - u_{stop}), \\qquad \\alpha \\in [0, 1],
$$

where each condition is a quadratic $q(\\alpha) = a\\alpha^2 + b\\alpha + c$ with
$q(0) = c \\ge 0$ whenever the current state is safe (the paper's Theorem 1:
the stop action keeps every barrier at $\\eta\\, h(\\xi_k) \\ge 0$). The largest
$\\alpha$ with every $q \\ge 0$ on $[0, \\alpha]$ is computed in closed
form (`first_crossing`), verified, and used.
In joint mode builders may add a global requirement (the predicted communication graph
stays connected, `ConnectivityBuilder.joint_requirement`), which can only pull
$\\alpha$ back further. So the joint output is exactly safe, whatever the QP
backend's accuracy; `alpha < 1` is reported as the step's `shield_fallback`.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_coverage.shield.constraints.base import (
    ConstraintBuilder,
    ShieldState,
    first_crossing,
    sqnorm,
)
from safe_coverage.shield.constraints.neighbours import CUT_MARGIN

__all__ = [
    "Certified",
    "stack_quadratics",
    "stack_tightenings",
    "cut_proof",
    "robust_constants",
    "largest_alpha",
    "joint_requirement",
    "requirement_holds",
    "certify_joint",
    "certify_local",
    "joint_margins",
    "joint_violation",
]

#: Relative step back from a computed root, so that rounding cannot land beyond it.
ROOT_SHRINK = 1e-9


@dataclass
class Certified:
    """Result of a certification.

    Attributes:
        action: `[B, N, 2]` the certified action.
        alpha: `[B]` (joint) or `[B, N]` (local) the step along the segment used.
        exact_ok: where the candidate itself satisfied every exact condition.
        pulled_back: where `alpha < 1`.
    """

    action: Tensor
    alpha: Tensor
    exact_ok: Tensor
    pulled_back: Tensor


def stack_quadratics(
    builders: Sequence[ConstraintBuilder],
    state: ShieldState,
    direction: Tensor,
    *,
    local: bool = False,
) -> tuple[Tensor, Tensor, Tensor]:
    """Concatenate every builder's condition coefficients along `u_stop + alpha * direction`.

    Returns:
        `(a, b, c)`: `[B, C]` (joint, every condition of the batch element) or
        `[B, N, C]` (`local=True`: the conditions agent `i` certifies alone).
    """
    parts_a, parts_b, parts_c = [], [], []
    for builder in builders:
        if local:
            a, b, c = builder.local_quadratic(state, direction)
            shape = (state.batch_size, state.n_agents, -1)
        else:
            a, b, c = builder.quadratic(state, direction)
            shape = (state.batch_size, -1)
        parts_a.append(a.reshape(shape))
        parts_b.append(b.reshape(shape))
        parts_c.append(c.reshape(shape))
    if state.neighbours is not None:  # joint: [B, N] more conditions, decentralized: [B, N, 1]
        a, b, c = cut_proof(state, direction)
        shape = (state.batch_size, state.n_agents, -1) if local else (state.batch_size, -1)
        parts_a.append(a.reshape(shape))
        parts_b.append(b.reshape(shape))
        parts_c.append(c.reshape(shape))
    if not parts_a:
        z = state.xi.new_zeros(
            (state.batch_size, state.n_agents, 0) if local else (state.batch_size, 0)
        )
        return z, z, z
    return torch.cat(parts_a, -1), torch.cat(parts_b, -1), torch.cat(parts_c, -1)


def cut_proof(state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    r"""The condition that proves the pairs the sparse structure left out (docs/shield.md,
    "Which pairs the shield keeps"): $\rho'^2 - \|u_i - u_{stop,i}\|^2 \ge 0$ with
    $\rho' = (1 + \epsilon_{cut})\, \rho$ (`CUT_MARGIN`), the reach the cut radii were
    derived for, along `u_stop + alpha * direction`: `(a, b, c)`, each `[B, N, 1]`. Every
    action that meets the speed and acceleration conditions meets it, so it never changes
    the verdict; it makes the proof's premise part of what is checked."""
    rho = state.neighbours.reach * (1 + CUT_MARGIN)
    a = -sqnorm(direction).unsqueeze(-1)
    return a, torch.zeros_like(a), torch.full_like(a, rho * rho)


def stack_tightenings(
    builders: Sequence[ConstraintBuilder], state: ShieldState, *, local: bool = False
) -> Tensor | None:
    """Every builder's `tightening` (`local_tightening` with `local=True`) in the layout
    of `stack_quadratics`, or `None` when no builder is tightened (the exact model)."""
    ts = [b.local_tightening(state) if local else b.tightening(state) for b in builders]
    if all(t is None for t in ts):
        return None
    shape = (state.batch_size, state.n_agents, -1) if local else (state.batch_size, -1)
    parts = []
    for builder, t in zip(builders, ts):
        if t is None:  # an untightened builder: zeros in its layout
            quad = builder.local_quadratic if local else builder.quadratic
            t = torch.zeros_like(quad(state, torch.zeros_like(state.u_stop))[2])
        parts.append(t.reshape(shape))
    if state.neighbours is not None:  # the cut's proof is not tightened
        parts.append(state.xi.new_zeros(state.batch_size, state.n_agents, 1).reshape(shape))
    return torch.cat(parts, -1)


def robust_constants(c: Tensor, t: Tensor | None) -> tuple[Tensor, Tensor]:
    r"""`(c_robust, c_line)` from the exact conditions' constants `c` and their tightening `t`.

    `c_robust = max(c, 0) - t` is the robust condition at the stop action (rounding-level
    negative `c` clamped, as without a disturbance). Where it is `>= 0` the line search
    keeps the robust condition; where the stop action itself does not meet it (a state in
    the band next to a barrier, docs/shield.md "Robust margins") the line search keeps the
    exact one, `max(c, 0)`, which the stop action always meets.
    """
    c0 = c.clamp_min(0.0)
    if t is None:
        return c0, c0
    c_rob = c0 - t
    return c_rob, torch.where(c_rob >= 0, c_rob, c0)


def _holds(a: Tensor, b: Tensor, c: Tensor, alpha: Tensor) -> Tensor:
    """Every `q_k(alpha) >= 0` (reduces the last dim; a float `amin` is much cheaper
    on CPU than a bool `all` over a short last dim)."""
    if a.shape[-1] == 0:
        return torch.ones(a.shape[:-1], dtype=torch.bool, device=a.device)
    al = alpha.unsqueeze(-1)
    return ((a * al + b) * al + c).amin(-1) >= 0


def largest_alpha(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """Largest `alpha in [0, 1]` with every `q_k >= 0` on `[0, alpha]` (reduces the last dim).

    Closed form, then verified by evaluating every `q_k` at the result; where the check
    fails (rounding next to a root) a slightly smaller alpha is tried, then 0.
    """
    if a.shape[-1] == 0:
        return torch.ones(a.shape[:-1], dtype=a.dtype, device=a.device)
    root = first_crossing(a, b, c).amin(-1)
    alpha = root.clamp(max=1.0)
    alpha = torch.where(alpha < 1, alpha * (1 - ROOT_SHRINK), alpha)
    backup = alpha * (1 - 1e-6)
    return torch.where(
        _holds(a, b, c, alpha),
        alpha,
        torch.where(_holds(a, b, c, backup), backup, torch.zeros_like(alpha)),
    )


def joint_requirement(
    builders: Sequence[ConstraintBuilder], state: ShieldState, direction: Tensor, alpha: Tensor
) -> Tensor:
    """Apply every builder's `joint_requirement` in turn, `[B]`."""
    for builder in builders:
        alpha = builder.joint_requirement(state, direction, alpha)
    return alpha


def requirement_holds(
    builders: Sequence[ConstraintBuilder], state: ShieldState, direction: Tensor, alpha: Tensor
) -> Tensor:
    """`[B]` bool: every builder's joint requirement holds at `alpha` itself."""
    ok = torch.ones(state.batch_size, dtype=torch.bool, device=state.device)
    for builder in builders:
        ok = ok & builder.requirement_holds(state, direction, alpha)
    return ok


def _pull_back(a: Tensor, b: Tensor, c: Tensor, ok_rows: Tensor, ones: Tensor) -> Tensor:
    """`1` where `ok_rows`, else `largest_alpha` (eager: on the failing subset only)."""
    if torch.compiler.is_compiling():
        return torch.where(ok_rows, ones, largest_alpha(a, b, c))
    bad = (~ok_rows).reshape(-1).nonzero().squeeze(-1)
    alpha = ones.clone()
    if bad.numel():
        C = a.shape[-1]
        pick = [t.reshape(-1, C).index_select(0, bad) for t in (a, b, c)]
        alpha.view(-1).index_copy_(0, bad, largest_alpha(*pick))
    return alpha


def certify_joint(
    builders: Sequence[ConstraintBuilder],
    state: ShieldState,
    candidate: Tensor,
    trusted: Tensor | None = None,
) -> Certified:
    """Certify one joint action per batch element.

    Args:
        builders: the constraint builders.
        state: the step's state.
        candidate: `[B, N, 2]` the QP's answer (finite).
        trusted: `[B]` bool, where the backend reported `SOLVED` (only used for the
            report: an untrusted candidate that passes every exact check is kept).

    Returns:
        `Certified` with `alpha [B]`; `alpha < 1` only where a check failed.
    """
    direction = candidate - state.u_stop
    a, b, c = stack_quadratics(builders, state, direction)
    # a barrier below 0 by rounding (unsafe_tol) must only not decrease; robust margins:
    # robust where the stop action meets them, exact elsewhere (robust_constants)
    tight = stack_tightenings(builders, state)
    c, c_line = robust_constants(c, tight)
    ones = torch.ones(state.batch_size, dtype=state.dtype, device=state.device)
    ok_rows = _holds(a, b, c, ones)
    if tight is not None:  # the robust graph requirement, at the candidate itself
        ok_rows = ok_rows & requirement_holds(builders, state, direction, ones)
        c = c_line
    alpha_rows = _pull_back(a, b, c, ok_rows, ones)  # verified: rows hold on [0, alpha_rows]
    alpha = joint_requirement(builders, state, direction, alpha_rows)
    # Verify where the requirement pulled back: it must hold at the final alpha, and so
    # must every row (they hold on [0, alpha_rows]; checked again against rounding).
    changed = alpha < alpha_rows
    if torch.compiler.is_compiling() or bool(changed.any()):
        again = joint_requirement(builders, state, direction, alpha)
        fail = (again < alpha) | (changed & ~_holds(a, b, c, alpha))
        alpha = torch.where(fail, torch.zeros_like(alpha), alpha)
    exact_ok = ok_rows & (alpha >= 1)
    action = torch.where(
        (alpha >= 1).view(-1, 1, 1), candidate, state.u_stop + alpha.view(-1, 1, 1) * direction
    )
    if trusted is not None:
        exact_ok = exact_ok & trusted
    return Certified(action=action, alpha=alpha, exact_ok=exact_ok, pulled_back=alpha < 1)


def certify_local(
    builders: Sequence[ConstraintBuilder],
    state: ShieldState,
    candidate: Tensor,
    trusted: Tensor | None = None,
    pull_back: bool = True,
) -> Certified:
    """Certify every agent's action on its own (decentralized mode), `alpha [B, N]`.

    Agent `i` checks only the conditions it is responsible for
    (`local_margin`): its agent-level conditions, half of every
    convex pairwise row, the midpoint disc of every maintained edge. If every agent
    satisfies its own, every exact pairwise condition holds jointly.

    `pull_back=False` skips the line search: an agent whose candidate fails gets
    `alpha = 0` (the stop action). A compiled graph that expects no failures uses it
    and certifies again, with the line search, only if some agent failed.
    """
    direction = candidate - state.u_stop
    a, b, c = stack_quadratics(builders, state, direction, local=True)
    c, c_line = robust_constants(c, stack_tightenings(builders, state, local=True))
    ones = torch.ones(state.batch_size, state.n_agents, dtype=state.dtype, device=state.device)
    ok_rows = _holds(a, b, c, ones)
    c = c_line
    if pull_back:
        alpha = _pull_back(a, b, c, ok_rows, ones)
    else:
        alpha = torch.where(ok_rows, ones, torch.zeros_like(ones))
    action = torch.where(
        (alpha >= 1).unsqueeze(-1), candidate, state.u_stop + alpha.unsqueeze(-1) * direction
    )
    exact_ok = ok_rows if trusted is None else ok_rows & trusted
    return Certified(action=action, alpha=alpha, exact_ok=exact_ok, pulled_back=alpha < 1)


def joint_margins(
    builders: Sequence[ConstraintBuilder], state: ShieldState, u: Tensor
) -> dict[str, Tensor]:
    """Every builder's exact margins at `u` (direct evaluation; robust: minus the
    builder's `tightening`), `{name: [B, C]}`."""
    out: dict[str, Tensor] = {}
    for builder in builders:
        key = builder.name
        while key in out:
            key = key + "_"
        m = builder.margin(state, u)
        t = builder.tightening(state)
        if t is not None:
            m = m - t
        out[key] = m.reshape(state.batch_size, -1)
    return out


def joint_violation(
    builders: Sequence[ConstraintBuilder], state: ShieldState, u: Tensor
) -> tuple[Tensor, Tensor]:
    """Diagnostics: `(max violation [B] >= 0, predicted graph requirement broken [B])`.

    The violation is `max(0, -min margin)` over every exact condition (direct
    evaluation); the requirement flag is each builder's joint requirement at `alpha = 1`.
    """
    margins = joint_margins(builders, state, u)
    if margins:
        worst = torch.cat(list(margins.values()), -1)
        worst = (
            worst.amin(-1) if worst.shape[-1] else torch.zeros(state.batch_size, dtype=state.dtype)
        )
    else:
        worst = torch.zeros(state.batch_size, dtype=state.dtype, device=state.device)
    ones = torch.ones(state.batch_size, dtype=state.dtype, device=state.device)
    broken = joint_requirement(builders, state, u - state.u_stop, ones) < 1
    return (-worst).clamp_min(0.0), broken
