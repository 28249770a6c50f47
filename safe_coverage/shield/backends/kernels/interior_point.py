"""A primal-dual interior point for batched QPs, any `n` (the torch backend's `method="ipm"`).

Mehrotra predictor-corrector on `G x + s = h, s, z >= 0` with the normal equations
`(P + G' diag(z/s) G) dx = r` solved by a batched Cholesky factorisation, a fixed
iteration cap, per-problem convergence and infeasibility detection (a problem that
has converged is frozen while the rest continue), then an active-set *polish*: the
equality-constrained QP on the IPM's active set is solved exactly and kept where it
passes the KKT check, which brings the answer to round-off. The IPM
works in float64 by default (float32 problems are upcast and cast back).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from safe_coverage.shield.backends.kernels.projection import default_tol
from safe_coverage.shield.qp import QPStatus, rownorm

__all__ = ["interior_point"]

_SOLVED, _INFEASIBLE, _MAX_ITER, _ERROR = (
    int(s) for s in (QPStatus.SOLVED, QPStatus.INFEASIBLE, QPStatus.MAX_ITER, QPStatus.ERROR)
)


def _max_step(v: Tensor, dv: Tensor) -> Tensor:
    """Largest `a <= 1` with `v + a dv >= 0` per problem (`v > 0`)."""
    ratio = torch.where(
        dv < 0, -v / torch.where(dv < 0, dv, -torch.ones_like(dv)), torch.full_like(v, math.inf)
    )
    return ratio.amin(-1).clamp(max=1.0) if v.shape[-1] > 0 else torch.ones_like(v[..., 0])


def _ipm_iteration(
    P: Tensor,
    q: Tensor,
    G: Tensor,
    h: Tensor,
    x: Tensor,
    s: Tensor,
    z: Tensor,
    rd: Tensor,
    rp: Tensor,
    frozen: Tensor,
    reg: float,
    mu_min: float,
    floor: float,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """One Mehrotra predictor-corrector step for every problem not `frozen`.

    `rd = P x + q + G'z` and `rp = G x + s - h` are the current residuals (the
    caller has them from its convergence test).

    Returns:
        `(x, s, z, chol_failed)`.
    """
    m = G.shape[1]
    Gt = G.transpose(1, 2)
    mu = (s * z).sum(-1, keepdim=True) / m
    w = z / s
    M = P + torch.einsum("bmi,bm,bmj->bij", G, w, G)
    eye = torch.eye(P.shape[-1], dtype=P.dtype, device=P.device)
    M = M + reg * (1.0 + M.diagonal(dim1=-2, dim2=-1).abs().amax(-1)).view(-1, 1, 1) * eye
    L, info = torch.linalg.cholesky_ex(M)
    failed = info > 0
    L = torch.where(failed.view(-1, 1, 1), eye.expand_as(L), L)

    def direction(rc: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        rhs = -rd + (Gt @ (rc / s - w * rp).unsqueeze(-1)).squeeze(-1)
        dx = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
        Gdx = (G @ dx.unsqueeze(-1)).squeeze(-1)
        ds = -rp - Gdx
        dz = w * (rp + Gdx) - rc / s
        return dx, ds, dz

    sz = s * z
    dx, ds, dz = direction(sz)
    a = torch.minimum(_max_step(s, ds), _max_step(z, dz)).unsqueeze(-1)
    mu_aff = ((s + a * ds) * (z + a * dz)).sum(-1, keepdim=True) / m
    sigma = (mu_aff / mu).clamp(0.0, 1.0) ** 3
    dx, ds, dz = direction(sz + ds * dz - (sigma * mu).clamp_min(mu_min))
    a = (0.99 * torch.minimum(_max_step(s, ds), _max_step(z, dz))).clamp(max=1.0).unsqueeze(-1)
    a = torch.where((frozen | failed).unsqueeze(-1), torch.zeros_like(a), a)
    x = x + a * dx
    s = (s + a * ds).clamp_min(floor)
    z = (z + a * dz).clamp_min(floor)
    return x, s, z, failed


def _polish(
    P: Tensor, q: Tensor, G: Tensor, h: Tensor, x: Tensor, s: Tensor, z: Tensor, tol: float
) -> tuple[Tensor, Tensor, Tensor]:
    """Re-solve each problem on the IPM's active set exactly; keep it where KKT holds.

    The active set is guessed as the (at most `n`) rows with the largest `z / s`
    among those with `z > s`; the equality-constrained QP on it is solved through
    the `k x k` system `(G_A P^-1 G_A') lam = G_A P^-1 (-q) - h_A`. The polished
    point is accepted only if it is primal feasible and `lam >= 0` (within `tol`),
    i.e. only if it satisfies the KKT conditions of the full problem.

    Returns:
        `(x, z, accepted)`.
    """
    B, m, n = G.shape
    k = min(n, m)
    vals, idx = (z / s).topk(k, dim=-1)
    act = vals > 1.0
    GK = G.gather(1, idx.unsqueeze(-1).expand(B, k, n))
    hK = h.gather(1, idx)
    LP, info_p = torch.linalg.cholesky_ex(P)
    Y = torch.cholesky_solve(GK.transpose(1, 2), LP)  # P^-1 G_K'   [B, n, k]
    xu = torch.cholesky_solve(-q.unsqueeze(-1), LP).squeeze(-1)
    both = act.unsqueeze(-1) & act.unsqueeze(-2)
    eye = torch.eye(k, dtype=P.dtype, device=P.device)
    S = torch.where(both, GK @ Y, torch.zeros_like(both, dtype=P.dtype)) + torch.diag_embed(
        (~act).to(P.dtype)
    )
    rhs = torch.where(act, (GK @ xu.unsqueeze(-1)).squeeze(-1) - hK, torch.zeros_like(hK))
    LS, info_s = torch.linalg.cholesky_ex(S)
    LS = torch.where((info_s > 0).view(B, 1, 1), eye.expand(B, k, k), LS)
    lam = torch.cholesky_solve(rhs.unsqueeze(-1), LS).squeeze(-1)
    lam = torch.where(act, lam, torch.zeros_like(lam))
    xp = xu - (Y @ lam.unsqueeze(-1)).squeeze(-1)
    scale = 1.0 + h.abs().amax(-1) + xp.abs().amax(-1)
    viol = ((G @ xp.unsqueeze(-1)).squeeze(-1) - h).amax(-1)
    ok = (
        (info_p == 0)
        & (info_s == 0)
        & torch.isfinite(xp).all(-1)
        & (viol <= tol * scale)
        & (lam >= -tol * (1.0 + lam.abs().amax(-1, keepdim=True))).all(-1)
    )
    zp = torch.zeros_like(z).scatter(1, idx, lam.clamp_min(0.0))
    x = torch.where(ok.unsqueeze(-1), xp, x)
    z = torch.where(ok.unsqueeze(-1), zp, z)
    return x, z, ok


def interior_point(
    P: Tensor,
    q: Tensor,
    G: Tensor,
    h: Tensor,
    *,
    max_iter: int = 50,
    eps: float | None = None,
    eps_inf: float | None = None,
    polish: bool = True,
    step_fn: Callable[..., tuple[Tensor, ...]] | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Batched primal-dual interior point for `min 0.5 x'Px + q'x s.t. G x <= h`.

    Args:
        P: `[B, n, n]` SPD Hessians.
        q: `[B, n]`.
        G: `[B, m, n]` (`m >= 1`; neutral rows `0 x <= 1` are fine).
        h: `[B, m]`.
        max_iter: iteration cap.
        eps: tolerance on the scaled primal residual, dual residual and largest
            complementarity product; `None`: 1e-10 (float64) or 1e-6 (float32).
        eps_inf: primal infeasibility certificate tolerance; `None`: 1e-9 / 1e-5.
        polish: re-solve on the final active set (see `_polish`).
        step_fn: replacement for the iteration kernel (e.g. a compiled one).

    Returns:
        `(x, z, status, iterations, polished)` with `status` the `[B]`
        `QPStatus` codes, `iterations` the `[B]` iteration counts and
        `polished` where the active-set polish was accepted.

    Examples:
        >>> import torch
        >>> P = torch.eye(3, dtype=torch.float64).expand(1, 3, 3)
        >>> q = -torch.tensor([[1.0, 2.0, 3.0]], dtype=torch.float64)
        >>> G = torch.ones(1, 1, 3, dtype=torch.float64)
        >>> h = torch.zeros(1, 1, dtype=torch.float64)
        >>> x, z, status, _, _ = interior_point(P, q, G, h)
        >>> [round(v, 9) + 0.0 for v in x[0].tolist()], round(z.item(), 9), status.tolist()
        ([-1.0, 0.0, 1.0], 2.0, [0])
    """
    B, m, n = G.shape
    dtype, dev = P.dtype, P.device
    eps = eps if eps is not None else default_tol(dtype, 1e-10, 1e-6)
    eps_inf = eps_inf if eps_inf is not None else default_tol(dtype, 1e-9, 1e-5)
    reg = default_tol(dtype, 1e-14, 1e-9)
    step_fn = step_fn or _ipm_iteration

    # Unit-norm rows: scale-free tolerances and better conditioning.
    norm = rownorm(G)
    nz = norm > torch.finfo(dtype).tiny ** 0.5
    inv = torch.where(nz, 1.0 / torch.where(nz, norm, torch.ones_like(norm)), torch.ones_like(norm))
    G = G * inv.unsqueeze(-1)
    h = h * inv

    # CVXOPT-style start: (P + G'G) x = -q + G'h, s = h - G x, shifted to be positive.
    Gt = G.transpose(1, 2)
    M0 = P + Gt @ G
    L0, info0 = torch.linalg.cholesky_ex(M0)
    x = torch.cholesky_solve((-q + (Gt @ h.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1), L0).squeeze(
        -1
    )
    x = torch.where((info0 > 0).unsqueeze(-1), torch.zeros_like(x), x)
    s = h - (G @ x.unsqueeze(-1)).squeeze(-1)
    z = -s
    s = s + (1.0 - s.amin(-1, keepdim=True)).clamp_min(0.0)
    z = z + (1.0 - z.amin(-1, keepdim=True)).clamp_min(0.0)

    def merit(P: Tensor, q: Tensor, G: Tensor, h: Tensor, x: Tensor, s: Tensor, z: Tensor):
        """Largest scaled KKT residual per problem (converged when <= eps).

        Returns:
            `(error, P x + q + G'z, G x + s - h, G'z)`.
        """
        Px = torch.einsum("bij,bj->bi", P, x)
        Gtz = torch.einsum("bmn,bm->bn", G, z)
        Gx = torch.einsum("bmn,bn->bm", G, x)
        q_scale, h_scale = q.abs().amax(-1), h.abs().amax(-1)
        rd = (Px + q + Gtz).abs().amax(-1)
        rd = rd / (
            1.0 + torch.maximum(torch.maximum(Px.abs().amax(-1), Gtz.abs().amax(-1)), q_scale)
        )
        rp = (Gx + s - h).abs().amax(-1) / (1.0 + torch.maximum(Gx.abs().amax(-1), h_scale))
        gap = (s * z).amax(-1) / (1.0 + (x * (Px + q)).sum(-1).abs())
        return torch.maximum(torch.maximum(rd, rp), gap), Px + q + Gtz, Gx + s - h, Gtz

    floor = torch.finfo(dtype).tiny ** 0.25  # s*z, s*z*z stay normal (no denormals)
    # Full-batch results, and the working set (problems still iterating). Once a
    # quarter of the working set has finished, it is compacted so that converged
    # problems stop costing work.
    out = {
        "x": x,
        "s": s,
        "z": z,
        "best_x": x,
        "best_z": z,
        "best_err": torch.full((B,), math.inf, dtype=dtype, device=dev),
        "status": torch.full((B,), _MAX_ITER, dtype=torch.long, device=dev),
        "iters": torch.zeros(B, dtype=torch.long, device=dev),
    }
    data = {"P": P, "q": q, "G": G, "h": h}
    work = dict(out)
    idx = torch.arange(B, device=dev)
    frozen = torch.zeros(B, dtype=torch.bool, device=dev)

    def write_back() -> None:
        for key, value in work.items():
            out[key] = out[key].index_copy(0, idx, value)

    for _ in range(max_iter + 1):
        w, d = work, data
        err, r_dual, r_prim, Gtz = merit(d["P"], d["q"], d["G"], d["h"], w["x"], w["s"], w["z"])
        improved = (err < w["best_err"]) & ~frozen
        w["best_x"] = torch.where(improved.unsqueeze(-1), w["x"], w["best_x"])
        w["best_z"] = torch.where(improved.unsqueeze(-1), w["z"], w["best_z"])
        w["best_err"] = torch.where(improved, err, w["best_err"])
        conv = err <= eps
        z1 = w["z"].sum(-1)
        hz = (d["h"] * w["z"]).sum(-1) / z1
        infeasible = (hz < -eps_inf) & (Gtz.abs().amax(-1) / z1 <= eps_inf * hz.abs())
        finite = torch.isfinite(w["x"]).all(-1) & torch.isfinite(w["z"]).all(-1)
        finite = finite & torch.isfinite(w["s"]).all(-1)
        status = w["status"]
        status = torch.where(conv & ~frozen, torch.full_like(status, _SOLVED), status)
        status = torch.where(
            infeasible & ~conv & ~frozen, torch.full_like(status, _INFEASIBLE), status
        )
        status = torch.where(~finite & ~frozen, torch.full_like(status, _ERROR), status)
        w["status"] = status
        frozen = frozen | conv | infeasible | ~finite
        n_frozen = int(frozen.sum())
        if n_frozen == frozen.numel():
            break
        if n_frozen * 4 >= frozen.numel():
            write_back()
            keep = torch.nonzero(~frozen).squeeze(-1)
            idx = idx[keep]
            work = {key: value[keep] for key, value in work.items()}
            data = {key: value[keep] for key, value in data.items()}
            frozen, r_dual, r_prim = frozen[keep], r_dual[keep], r_prim[keep]
            w, d = work, data
        w["iters"] = w["iters"] + (~frozen).long()
        w["x"], w["s"], w["z"], failed = step_fn(
            d["P"],
            d["q"],
            d["G"],
            d["h"],
            w["x"],
            w["s"],
            w["z"],
            r_dual,
            r_prim,
            frozen,
            reg,
            0.1 * eps,
            floor,
        )
        w["status"] = torch.where(
            failed & ~frozen, torch.full_like(w["status"], _ERROR), w["status"]
        )
        frozen = frozen | failed
    write_back()
    s, status, iters = out["s"], out["status"], out["iters"]
    # Converged/infeasible problems were frozen at their final iterate; the others
    # (iteration cap, numerical trouble) return their best iterate.
    x, z = out["best_x"], out["best_z"]
    polished = torch.zeros(B, dtype=torch.bool, device=dev)
    if polish:
        # A polished point that passes the KKT check is optimal, whatever the IPM said.
        x, z, polished = _polish(P, q, G, h, x, s, z, eps)
        status = torch.where(polished, torch.full_like(status, _SOLVED), status)
    z = z * inv
    return x, z, status, iters, polished
