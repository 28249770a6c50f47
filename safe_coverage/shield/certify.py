r"""Stage 3 of the shield, **certify**: the exact check of the QP's answer and the outputs.

The QP's answer $u_{qp}$ (stage 2) is checked against every *exact* condition along
the segment from the stop action (`certificate.certify_joint` / `certify_local`):

$$
u(\alpha) = u_{stop} + \alpha\,(u_{qp} - u_{stop}), \qquad \alpha \in [0, 1],
$$

and pulled back to the largest $\alpha$ at which every condition holds (the stop
action, $\alpha = 0$, satisfies them whenever the state is safe). Then the outputs are
assembled: the executed action (the nominal itself, bit-exact, where it passed; the
stop action where the state was unsafe), the correction
$\|u_{safe} - \tilde u\|$, the intervention flags and the fallback flag (the
certificate had to act, or the nominal was not finite).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from safe_coverage.shield import certificate as cert
from safe_coverage.shield.build import Screen
from safe_coverage.shield.constraints.base import ConstraintBuilder
from safe_coverage.shield.constraints.state import ShieldState

__all__ = ["Outcome", "CertifyStage", "delivered_dtype"]


def delivered_dtype(dtype: torch.dtype) -> torch.dtype:
    r"""The dtype the executed action is delivered in: the nominal's, at least `float32`.

    A float16 / bfloat16 nominal gets a float32 action: rounding the certified action to
    8-11 significant bits moves it by up to $2^{-9} \|u\|$, which breaks the speed and
    acceleration bounds and the barriers (the stop action $-v / \Delta t$ itself is not
    representable), whereas float32 rounding stays within the shield's `unsafe_tol`.
    """
    return torch.promote_types(dtype, torch.float32)


@dataclass
class Outcome:
    """The certify stage's output over the flat batch (`B` environments, `N` agents).

    Attributes:
        action: `[B, N, 2]` the executed action, in `delivered_dtype` of the nominal's.
        correction: `[B, N, 1]` `||action - nominal||` (non-finite nominals count as 0).
        intervened: `[B, N, 1]` bool.
        fallback: `[B]` bool, the certificate acted (or the nominal was not finite).
        alpha: the certificate's step, `[B]` joint, `[B, N]` decentralized.
        fallback_agent: decentralized: `[B, N]` the agent's certificate acted.
        pending: without the line search: whether an agent that needed it failed its
            check (then the step is certified again, with it).
    """

    action: Tensor
    correction: Tensor
    intervened: Tensor
    fallback: Tensor
    alpha: Tensor
    fallback_agent: Tensor | None = None
    pending: Tensor | None = None


class CertifyStage:
    """The certify stage of one shield (see the module docstring).

    Args:
        builders: the shield's constraint builders (read at every call).

    Keyword Args:
        local: decentralized mode (every agent certifies its own conditions).
        intervention_tol: `intervened` is `correction > intervention_tol`.
        dtype: the computing dtype.
    """

    def __init__(
        self,
        builders: Sequence[ConstraintBuilder],
        *,
        local: bool,
        intervention_tol: float,
        dtype: torch.dtype,
    ) -> None:
        self.builders = builders
        self.local = local
        self.intervention_tol = intervention_tol
        self.dtype = dtype

    def __call__(
        self,
        state: ShieldState,
        u_raw: Tensor,
        screen: Screen,
        u_qp: Tensor,
        solved: Tensor,
        pull_back: bool = True,
    ) -> Outcome:
        """Certify the QP's answers and build the outputs.

        Args:
            state: the step's state.
            u_raw: `[B, N, 2]` the nominal as given.
            screen: the build stage's nominal check.
            u_qp: `[Q, n, 2]` the QP's answers (the nominal where none was needed).
            solved: `[Q]` the backend solved the problem.
            pull_back: decentralized only; `False`: no line search (an agent whose
                answer fails gets the stop action, and `pending` says so).
        """
        B, N = state.batch_size, state.n_agents
        builders = list(self.builders)
        u_nom, unsafe, need, nom_ok = screen.nominal, screen.unsafe, screen.need, screen.nominal_ok
        cand = u_qp.reshape(B, N, 2)
        fallback_agent = pending = None
        if not self.local:
            res = cert.certify_joint(builders, state, cand, solved)
            safe = torch.where(need.view(B, 1, 1), res.action, u_nom)
            alpha = torch.where(need, res.alpha, torch.ones_like(res.alpha))
            fallback = unsafe | (need & ~res.exact_ok)
            safe = torch.where(unsafe.view(B, 1, 1), state.u_stop, safe)
            pass_agent = screen.passed.unsqueeze(-1).expand(B, N)
        else:
            res = cert.certify_local(
                builders, state, cand, solved.reshape(B, N), pull_back=pull_back
            )
            if not pull_back:
                pending = (need & (res.alpha < 1)).any()
            safe = torch.where(need.unsqueeze(-1), res.action, u_nom)
            alpha = torch.where(need, res.alpha, torch.ones_like(res.alpha))
            fallback_agent = unsafe | (need & ~res.exact_ok)
            safe = torch.where(unsafe.unsqueeze(-1), state.u_stop, safe)
            pass_agent = screen.passed
            fallback = fallback_agent.any(-1)
        out = delivered_dtype(u_raw.dtype)
        action = torch.where(pass_agent.unsqueeze(-1), u_raw.to(out), safe.to(out))
        u_in = u_raw.to(self.dtype)
        ref = torch.where(nom_ok.unsqueeze(-1), u_in, torch.zeros_like(u_in))
        corr = torch.hypot(*(action.to(self.dtype) - ref).unbind(-1)).unsqueeze(-1)
        intervened = (corr > self.intervention_tol) | ~nom_ok.unsqueeze(-1)
        return Outcome(
            action=action,
            correction=corr.clamp_max(torch.finfo(out).max).to(out),
            intervened=intervened,
            fallback=fallback | ~nom_ok.all(-1),
            alpha=alpha,
            fallback_agent=fallback_agent,
            pending=pending,
        )
