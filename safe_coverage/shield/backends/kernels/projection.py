"""What the torch and native kernels share: the projection form of a QP, unit rows,
and the default tolerances.

Every kernel solves the Euclidean projection $\\min_y |y - y_0|^2$ s.t. $A y \\le b$;
`projection_form` turns $\\min \\tfrac12 x^\\top P x + q^\\top x$ s.t. $G x \\le h$ into
it ($y = L^\\top x$ with $P = L L^\\top$) and `from_projection` maps the answer back.
"""

from __future__ import annotations

import torch
from torch import Tensor

from safe_coverage.shield.qp import rownorm

__all__ = ["default_tol", "unit_rows", "projection_form", "from_projection"]


def default_tol(dtype: torch.dtype, f64: float, f32: float) -> float:
    return f64 if dtype == torch.float64 else f32


def unit_rows(
    y0: Tensor, A: Tensor, b: Tensor, tol_rel: float
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Unit-norm rows of a projection problem and its scaled feasibility tolerance.

    Returns `(An, bn, inv, nonzero, const_infeasible, tol)`: zero rows become the
    neutral `0 y <= 1` (`inv = 0`); `const_infeasible [B]` marks a zero row with
    `b < 0`; `tol [B]` is `tol_rel (1 + |y0| + max |bn|)` over the non-zero rows.
    """
    norm = rownorm(A)
    nonzero = norm > torch.finfo(A.dtype).tiny ** 0.5
    inv = torch.where(nonzero, 1.0 / torch.where(nonzero, norm, torch.ones_like(norm)), 0.0)
    An = A * inv.unsqueeze(-1)
    bn = torch.where(nonzero, b * inv, torch.ones_like(b))
    const_infeasible = (~nonzero & (b < 0)).any(-1)
    scale = 1.0 + y0.abs().amax(-1)
    if A.shape[1] > 0:
        scale = scale + torch.where(nonzero, bn.abs(), 0.0).amax(-1)
    return An, bn, inv, nonzero, const_infeasible, tol_rel * scale


def projection_form(
    P: Tensor, q: Tensor, G: Tensor
) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
    """`min 1/2 x'Px + q'x s.t. Gx <= h` as the projection `min |y - y0|^2 s.t. Ay <= h`.

    `y = L'x` with `P = LL'`. Returns `(y0, A, L, chol_ok)`; `L` is `None` when
    `P = I` (then `y0 = -q`, `A = G`); `chol_ok [B]` is false where `P` is not
    positive definite (`L = I` there: the caller reports `ERROR`).
    """
    B, n = q.shape
    eye = torch.eye(n, dtype=P.dtype, device=P.device)
    chol_ok = torch.ones(B, dtype=torch.bool, device=P.device)
    if bool((P == eye).all()):
        return -q, G, None, chol_ok
    L, info = torch.linalg.cholesky_ex(P)
    chol_ok = info == 0
    L = torch.where(chol_ok.view(B, 1, 1), L, eye.expand(B, n, n))
    y0 = -torch.linalg.solve_triangular(L, q.unsqueeze(-1), upper=False).squeeze(-1)
    # A = G L^{-T}  <=>  A' = L^{-1} G'
    A = torch.linalg.solve_triangular(L, G.transpose(1, 2), upper=False).transpose(1, 2)
    return y0, A, L, chol_ok


def from_projection(y: Tensor, L: Tensor | None) -> Tensor:
    """`x = L'^{-1} y`, the inverse of `projection_form` (`L = None`: `x = y`)."""
    if L is None:
        return y
    return torch.linalg.solve_triangular(L.transpose(1, 2), y.unsqueeze(-1), upper=True).squeeze(-1)
