"""Inscribed regular polygons: the QP's inner approximation of a disc constraint."""

from __future__ import annotations

import math

import torch
from torch import Tensor

#: Circumradius factor of the QP polygons: a QP answer at a vertex keeps a margin of
#: ~2e-9 r^2 on the exact disc instead of sitting on it (no spurious certificate fallback).
POLYGON_SHRINK = 1.0 - 1e-9


def polygon_normals(sides: int, dtype=torch.float64) -> Tensor:
    """``[M, 2]`` outward unit normals of a regular ``M``-gon with a vertex at angle 0.

    The polygon inscribed in the disc of radius ``r`` is ``{z : n_m . z <= r cos(pi/M)}``.
    """
    k = torch.arange(sides, dtype=dtype)
    ang = (2 * k + 1) * math.pi / sides
    return torch.stack([torch.cos(ang), torch.sin(ang)], -1)


def rotate_to(normals: Tensor, direction: Tensor) -> Tensor:
    """Rotate ``normals [M, 2]`` so the polygon's vertex points along ``direction [..., 2]``.

    Returns ``[..., M, 2]``. A zero direction keeps the vertex at angle 0.
    """
    norm = direction.norm(dim=-1, keepdim=True)
    e_x = torch.tensor([1.0, 0.0], dtype=direction.dtype, device=direction.device)
    unit = torch.where(norm > 0, direction / norm.clamp_min(1e-300), e_x)
    cx, cy = unit[..., :1], unit[..., 1:]  # [..., 1]
    nx, ny = normals[:, 0], normals[:, 1]  # [M]
    return torch.stack([cx * nx - cy * ny, cy * nx + cx * ny], -1)


def check_sides(owner: str, sides: int) -> int:
    if isinstance(sides, bool) or not isinstance(sides, int) or sides < 3:
        raise ValueError(f"{owner}.sides={sides!r}: must be an integer >= 3")
    return sides
