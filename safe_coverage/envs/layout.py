"""Batched sampling of episode layouts: UAV start states, obstacles and PoIs.

The initial state always satisfies constraints (9)-(11): UAVs start at rest in a square
of side ``spawn_size`` (``spawn_size * sqrt(2) < R_c`` makes every pair a neighbour, so
the graph is complete and connected), at least ``2 R_m + spawn_margin`` apart, and every
obstacle lies at least ``R_o + spawn_margin`` outside that square. Rejection sampling
is vectorised over the batch; envs that still fail after ``max_tries`` rounds fall back
to a deterministic grid, which satisfies the spacing by construction (its capacity is
checked by :class:`~safe_coverage.envs.CoverageConfig`).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .config import CoverageConfig

__all__ = ["spawn_center", "sample_uavs", "sample_obstacles", "sample_pois"]


def spawn_center(cfg: CoverageConfig) -> tuple[float, float]:
    if cfg.spawn_center is None:
        return (cfg.area_size / 2, cfg.area_size / 2)
    return (float(cfg.spawn_center[0]), float(cfg.spawn_center[1]))


def _uniform(shape, low, high, gen, device, dtype) -> Tensor:
    return low + (high - low) * torch.rand(shape, generator=gen, device=device, dtype=dtype)


def _grid(cfg: CoverageConfig, device, dtype) -> Tensor:
    per_side = int(math.floor(cfg.spawn_size / cfg.spawn_spacing + 1e-9)) + 1
    step = cfg.spawn_size / (per_side - 1) if per_side > 1 else 0.0
    cx, cy = spawn_center(cfg)
    ij = [(i, j) for i in range(per_side) for j in range(per_side)][: cfg.n_agents]
    pts = [(cx - cfg.spawn_size / 2 + i * step, cy - cfg.spawn_size / 2 + j * step) for i, j in ij]
    return torch.tensor(pts, device=device, dtype=dtype)


def sample_uavs(
    cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype, max_tries: int = 64
) -> Tensor:
    """UAV start positions ``[batch, N, 2]``, pairwise at least ``spawn_spacing`` apart."""
    n = cfg.n_agents
    cx, cy = spawn_center(cfg)
    half = cfg.spawn_size / 2
    center = torch.tensor([cx, cy], device=device, dtype=dtype)
    eye = torch.eye(n, dtype=torch.bool, device=device)
    pos = center + _uniform((batch, n, 2), -half, half, gen, device, dtype)
    for _ in range(max_tries):
        d = (pos.unsqueeze(2) - pos.unsqueeze(1)).norm(dim=-1).masked_fill(eye, math.inf)
        bad = (d < cfg.spawn_spacing).any(-1)  # [batch, N]: this UAV is too close to another
        # keep the lowest-index UAV of every clashing pair, resample the others
        clash = (d < cfg.spawn_spacing) & torch.ones(n, n, dtype=torch.bool, device=device).tril(-1)
        redo = clash.any(-1)
        if not bool(bad.any()):
            return pos
        fresh = center + _uniform((batch, n, 2), -half, half, gen, device, dtype)
        pos = torch.where(redo.unsqueeze(-1), fresh, pos)
    d = (pos.unsqueeze(2) - pos.unsqueeze(1)).norm(dim=-1).masked_fill(eye, math.inf)
    failed = (d < cfg.spawn_spacing).flatten(1).any(-1)
    return torch.where(failed.view(-1, 1, 1), _grid(cfg, device, dtype).expand(batch, n, 2), pos)


def _square_clearance(p: Tensor, cfg: CoverageConfig) -> Tensor:
    """Euclidean distance from points ``[..., 2]`` to the start square."""
    cx, cy = spawn_center(cfg)
    c = torch.tensor([cx, cy], device=p.device, dtype=p.dtype)
    q = ((p - c).abs() - cfg.spawn_size / 2).clamp_min(0.0)
    return q.norm(dim=-1)


def obstacle_clearance(cfg: CoverageConfig) -> float:
    return cfg.obstacle_safe_distance + cfg.spawn_margin


def sample_obstacles(
    cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype, max_tries: int = 64
) -> Tensor:
    """Obstacle centres ``[batch, K, 2]`` outside the start square (clearance R_o + margin)."""
    k = cfg.n_obstacles
    if cfg.obstacle_positions is not None:
        fixed = torch.tensor(cfg.obstacle_positions, device=device, dtype=dtype).view(k, 2)
        return fixed.expand(batch, k, 2).clone()
    if k == 0:
        return torch.zeros(batch, 0, 2, device=device, dtype=dtype)
    need = obstacle_clearance(cfg)
    pos = _uniform((batch, k, 2), 0.0, cfg.area_size, gen, device, dtype)
    for _ in range(max_tries):
        bad = _square_clearance(pos, cfg) < need
        if not bool(bad.any()):
            return pos
        fresh = _uniform((batch, k, 2), 0.0, cfg.area_size, gen, device, dtype)
        pos = torch.where(bad.unsqueeze(-1), fresh, pos)
    # push any remaining offender radially out of the inflated square
    cx, cy = spawn_center(cfg)
    c = torch.tensor([cx, cy], device=device, dtype=dtype)
    bad = _square_clearance(pos, cfg) < need
    rel = pos - c
    scale = (cfg.spawn_size / 2 + need + 1e-3) / rel.abs().amax(-1, keepdim=True).clamp_min(1e-6)
    return torch.where(bad.unsqueeze(-1), c + rel * scale.clamp_min(1.0), pos)


def sample_pois(cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype) -> Tensor:
    """PoI positions ``[batch, M, 2]`` for ``cfg.poi_layout``.

    * ``uniform``: uniform in ``[margin, L - margin]^2`` (the paper's setting).
    * ``clustered``: three Gaussian clusters (std L/20) with uniform centres.
    * ``scattered``: four tight groups near the four corners, far from each other and
      from the start (the spirit of Fig. 9).
    * ``boundary``: uniform along a 1 m strip inside the border.
    """
    m, L, lo = cfg.n_pois, cfg.area_size, cfg.poi_margin
    hi = L - lo
    if cfg.poi_layout == "uniform":
        return _uniform((batch, m, 2), lo, hi, gen, device, dtype)
    if cfg.poi_layout in ("clustered", "scattered"):
        if cfg.poi_layout == "clustered":
            centers = _uniform((batch, 3, 2), lo + L / 10, hi - L / 10, gen, device, dtype)
            std = L / 20
        else:
            a, b = lo + L / 10, hi - L / 10
            corners = torch.tensor([[a, a], [a, b], [b, a], [b, b]], device=device, dtype=dtype)
            centers = corners.expand(batch, 4, 2)
            std = L / 40
        which = torch.randint(
            0, centers.shape[1], (batch, m), generator=gen, device=device
        )
        base = torch.gather(centers, 1, which.unsqueeze(-1).expand(batch, m, 2))
        noise = torch.randn((batch, m, 2), generator=gen, device=device, dtype=dtype) * std
        return (base + noise).clamp(lo, hi)
    # boundary: pick a side, a position along it and a depth within 1 m of the border
    side = torch.randint(0, 4, (batch, m), generator=gen, device=device)
    along = _uniform((batch, m), lo, hi, gen, device, dtype)
    depth = _uniform((batch, m), lo, min(lo + 1.0, L / 2), gen, device, dtype)
    x = torch.stack([depth, along, L - depth, along], -1).gather(-1, side.unsqueeze(-1)).squeeze(-1)
    y = torch.stack([along, depth, along, L - depth], -1).gather(-1, side.unsqueeze(-1)).squeeze(-1)
    return torch.stack([x, y], -1)
