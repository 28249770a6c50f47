"""Linear QP rows of a builder (`Rows`) and the small arithmetic on them.

Rows are batched inequalities `g . u <= h` over a last dim of size 2 (one agent's
input, or the difference `u_i - u_j` of a pair); see `ConstraintBuilder` for the
layouts.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Rows", "unit_rows", "dot", "sqnorm", "clamp_tiny"]


def dot(a: Tensor, b: Tensor) -> Tensor:
    """`a . b` over a last dim of size 2 (broadcasting); much faster than `(a * b).sum(-1)`."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def clamp_tiny(x: Tensor) -> Tensor:
    """`x` clamped below at the smallest normal number of its dtype (safe to divide by)."""
    return x.clamp_min(torch.finfo(x.dtype).tiny)


def sqnorm(a: Tensor) -> Tensor:
    """`||a||^2` over a last dim of size 2."""
    x, y = a[..., 0], a[..., 1]
    return x * x + y * y


@dataclass
class Rows:
    """Linear inequalities `g . u <= h` of one builder (see the module docstring).

    Attributes:
        g: `[B, N, r, 2]` (`coupling="agent"`: acts on `u_i`) or `[B, P, r, 2]`
            (`coupling="pair"`: acts on `u_i - u_j`).
        h: `[B, N, r]` / `[B, P, r]` right-hand sides.
        mask: bool, same shape as `h`; `True` where the row is active.
        coupling: `"agent"` or `"pair"`.
        norm: optional hint, `||g||` per row (a float, or a tensor broadcastable to
            `h`), when the builder knows it cheaply; `None`: unknown (computed).

    A `Rows` unpacks as `g, h, mask = rows`.
    """

    g: Tensor
    h: Tensor
    mask: Tensor
    coupling: str
    norm: Tensor | float | None = None

    def __iter__(self):
        return iter((self.g, self.h, self.mask))

    def __post_init__(self) -> None:
        if self.coupling not in ("agent", "pair"):
            raise ValueError(f"Rows.coupling={self.coupling!r}; accepted values: 'agent', 'pair'")
        if self.g.dim() != 4 or self.g.shape[-1] != 2 or self.g.shape[:-1] != self.h.shape:
            raise ValueError(
                f"Rows.g must be [B, N|P, r, 2] matching h {tuple(self.h.shape)}, got {tuple(self.g.shape)}"
            )
        if self.mask.shape != self.h.shape or self.mask.dtype != torch.bool:
            raise ValueError(f"Rows.mask must be a bool tensor of shape {tuple(self.h.shape)}")


def unit_rows(g: Tensor, h: Tensor, norm: Tensor | float | None, scale: float = 1.0):
    """`(g / ||g||, h / ||g||) * scale` using the `norm` hint of `Rows` when known."""
    if norm is None:
        inv = torch.rsqrt(clamp_tiny(sqnorm(g)))
    elif isinstance(norm, Tensor):
        inv = 1.0 / clamp_tiny(norm)
    else:
        if norm * 1.0 == 1.0 and scale == 1.0:
            return g, h
        return g * (scale / norm), h * (scale / norm)
    if scale != 1.0:
        inv = inv * scale
    inv = inv.expand_as(h) if inv.shape != h.shape else inv
    return g * inv.unsqueeze(-1), h * inv
