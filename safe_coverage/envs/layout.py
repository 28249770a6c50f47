"""Batched sampling of episode layouts: UAV start states, obstacles and PoIs.

The initial state always satisfies constraints (9)-(11): UAVs start at rest, at least
`2 R_m + spawn_margin` apart, connected with `spawn_margin` to spare below R_c, and
every obstacle at least `R_o + spawn_margin` from every UAV. `spawn_layout` picks how:

* `square` (the paper's scenarios): uniformly in a square of side `spawn_size`
  (`spawn_size * sqrt(2) < R_c` makes every pair a neighbour, so the graph is complete);
  every obstacle lies at least `R_o + spawn_margin` outside that square. Rejection
  sampling is vectorised over the batch; envs that still fail after `max_tries` rounds
  fall back to a deterministic grid, which satisfies the spacing by construction (its
  capacity is checked by `CoverageConfig`).
* `lattice`: a grid of `ceil(sqrt(N))` columns at step `lattice_spacing`, filled row by
  row, every coordinate jittered uniformly by up to `lattice_jitter`: connected through
  its grid links and separated by construction (`CoverageConfig` checks both bounds).
  Obstacles are kept out of the lattice's bounding square, as for `square`.
* `random_connected`: grown one UAV at a time: a new UAV lies at a uniform distance in
  `[2 R_m + spawn_margin, growth_radius]` and a uniform bearing from a uniformly chosen
  UAV already placed, inside the area and at least `2 R_m + spawn_margin` from every
  other (`GROWTH_CANDIDATES` draws per UAV and env at once, up to `max_tries` rounds of
  them); an env where no draw fits falls back to the lattice of `CoverageConfig.effective_lattice_spacing` around its
  root. Obstacles are drawn clear of every UAV.

With `spawn_region="random"` the layout's centre (the root UAV of `random_connected`) is
drawn per episode, uniformly among the centres that keep every UAV's disc (radius R_m)
inside the area; with fixed `obstacle_positions` a centre is redrawn until the layout's
bounding square clears every obstacle by `R_o + spawn_margin`, falling back to the
area's centre (checked at construction).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .config import CoverageConfig

__all__ = ["POI_LAYOUTS", "GROWTH_CANDIDATES", "spawn_center", "sample_spawn_centers", "sample_uavs",
           "sample_obstacles", "sample_pois", "lattice_offsets"]

GROWTH_CANDIDATES = 16
"""Candidate positions drawn at once per new UAV and env by `spawn_layout="random_connected"`."""

POI_LAYOUTS = ("uniform", "clustered", "scattered", "boundary")
"""The PoI layouts `poi_layout="mixed"` draws from, one per env and episode."""


def spawn_center(cfg: CoverageConfig) -> tuple[float, float]:
    """The fixed centre of the start square: `spawn_center`, or the area's centre (also
    the fallback of `spawn_region="random"`)."""
    if cfg.spawn_center is None:
        return (cfg.area_size / 2, cfg.area_size / 2)
    return (float(cfg.spawn_center[0]), float(cfg.spawn_center[1]))


def _uniform(shape, low, high, gen, device, dtype) -> Tensor:
    return low + (high - low) * torch.rand(shape, generator=gen, device=device, dtype=dtype)


def _fixed_center(cfg: CoverageConfig, batch: int, device, dtype) -> Tensor:
    return torch.tensor(spawn_center(cfg), device=device, dtype=dtype).expand(batch, 2)


def _grid(cfg: CoverageConfig, center: Tensor) -> Tensor:
    """The fallback grid `[batch, N, 2]` around every centre `[batch, 2]`."""
    per_side = int(math.floor(cfg.spawn_size / cfg.spawn_spacing + 1e-9)) + 1
    step = cfg.spawn_size / (per_side - 1) if per_side > 1 else 0.0
    ij = [(i, j) for i in range(per_side) for j in range(per_side)][: cfg.n_agents]
    pts = [(-cfg.spawn_size / 2 + i * step, -cfg.spawn_size / 2 + j * step) for i, j in ij]
    return center.unsqueeze(1) + torch.tensor(pts, device=center.device, dtype=center.dtype)


def _square_clearance(p: Tensor, cfg: CoverageConfig, center: Tensor) -> Tensor:
    """Euclidean distance from points `[batch, n, 2]` to the start layouts' bounding squares
    (side `spawn_extent`, centres `[batch, 2]`)."""
    q = ((p - center.unsqueeze(1)).abs() - cfg.spawn_extent / 2).clamp_min(0.0)
    return q.norm(dim=-1)


def lattice_offsets(cfg: CoverageConfig, spacing: float | None = None) -> list[tuple[float, float]]:
    """The N lattice points (no jitter) relative to the lattice's centre [m]: `ceil(sqrt(N))`
    columns at step `spacing` (default `effective_lattice_spacing`), filled row by row, so
    every point but the first links to its left or upper neighbour at one step."""
    s = cfg.effective_lattice_spacing if spacing is None else spacing
    cols, rows = cfg.lattice_shape
    x0, y0 = (cols - 1) * s / 2, (rows - 1) * s / 2
    return [((i % cols) * s - x0, (i // cols) * s - y0) for i in range(cfg.n_agents)]


def sample_spawn_centers(
    cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype, max_tries: int = 64
) -> Tensor:
    """Centres `[batch, 2]` of the start layouts (the root UAV of `random_connected`).

    `spawn_region="fixed"`: `spawn_center` (draws no random numbers). `"random"`: uniform
    in $[s/2 + R_m, W - s/2 - R_m]^2$ (side $s$ = `spawn_extent`, 0 for
    `random_connected`; area side $W$), so every UAV's disc lies inside the area; with
    fixed `obstacle_positions`, centres whose bounding square comes closer than
    `R_o + spawn_margin` to an obstacle are redrawn (`max_tries` rounds), then fall back
    to `spawn_center`.
    """
    if cfg.spawn_region == "fixed":
        return _fixed_center(cfg, batch, device, dtype).clone()
    lo = (0.0 if cfg.spawn_layout == "random_connected" else cfg.spawn_extent / 2) + cfg.uav_radius
    center = _uniform((batch, 2), lo, cfg.area_size - lo, gen, device, dtype)
    if cfg.obstacle_positions is None or cfg.n_obstacles == 0:
        return center
    fixed = torch.tensor(cfg.obstacle_positions, device=device, dtype=dtype).view(1, -1, 2)
    need = obstacle_clearance(cfg)

    def bad(c: Tensor) -> Tensor:
        return (_square_clearance(fixed.expand(batch, -1, 2), cfg, c) < need).any(-1)

    for _ in range(max_tries):
        redo = bad(center)
        if not bool(redo.any()):
            return center
        fresh = _uniform((batch, 2), lo, cfg.area_size - lo, gen, device, dtype)
        center = torch.where(redo.unsqueeze(-1), fresh, center)
    return torch.where(bad(center).unsqueeze(-1), _fixed_center(cfg, batch, device, dtype), center)


def sample_uavs(
    cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype, max_tries: int = 64,
    center: Tensor | None = None,
) -> Tensor:
    """UAV start positions `[batch, N, 2]` of `cfg.spawn_layout` around `center [batch, 2]`
    (default: `spawn_center`): pairwise at least `spawn_spacing` apart, connected."""
    if center is None:
        center = _fixed_center(cfg, batch, device, dtype)
    if cfg.spawn_layout == "lattice":
        return _lattice(cfg, center, gen)
    if cfg.spawn_layout == "random_connected":
        return _grow(cfg, center, gen)
    n = cfg.n_agents
    center = center.unsqueeze(1)  # [batch, 1, 2]
    half = cfg.spawn_size / 2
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
    return torch.where(failed.view(-1, 1, 1), _grid(cfg, center.squeeze(1)), pos)


def _lattice(cfg: CoverageConfig, center: Tensor, gen: torch.Generator | None,
             spacing: float | None = None) -> Tensor:
    """The jittered lattice `[batch, N, 2]` around every centre `[batch, 2]` (no jitter and
    no random draws with `gen=None`)."""
    grid = torch.tensor(lattice_offsets(cfg, spacing), device=center.device, dtype=center.dtype)
    pos = center.unsqueeze(1) + grid
    j = cfg.effective_lattice_jitter
    if gen is None or j == 0:
        return pos
    return pos + _uniform(pos.shape, -j, j, gen, center.device, center.dtype)


def _grow(cfg: CoverageConfig, root: Tensor, gen: torch.Generator, max_tries: int = 64) -> Tensor:
    """`random_connected`: the teams `[batch, N, 2]` grown from the roots `[batch, 2]`."""
    B, n, T = root.shape[0], cfg.n_agents, GROWTH_CANDIDATES
    dev, dt = root.device, root.dtype
    d_min, d_max, r_m = cfg.spawn_spacing, cfg.effective_growth_radius, cfg.uav_radius
    lo, hi = r_m, cfg.area_size - r_m
    pos = root.new_zeros(B, n, 2)
    pos[:, 0] = root
    stuck = torch.zeros(B, dtype=torch.bool, device=dev)
    rows = torch.arange(B, device=dev)
    for i in range(1, n):
        todo = ~stuck
        for _ in range(max_tries):
            u = torch.rand((B, T, 3), generator=gen, device=dev, dtype=dt)
            parent = (u[..., 0] * i).long().clamp_max(i - 1)  # uniform over the i placed UAVs
            r = d_min + (d_max - d_min) * u[..., 1]
            ang = (2 * math.pi) * u[..., 2]
            step = r.unsqueeze(-1) * torch.stack([ang.cos(), ang.sin()], -1)
            cand = pos[rows.unsqueeze(1), parent] + step  # [B, T, 2]
            inside = ((cand >= lo) & (cand <= hi)).all(-1)  # [B, T]
            dx = cand[..., 0].unsqueeze(-1) - pos[:, :i, 0].unsqueeze(1)
            dy = cand[..., 1].unsqueeze(-1) - pos[:, :i, 1].unsqueeze(1)
            ok = inside & ((dx * dx + dy * dy).amin(-1) >= d_min * d_min)  # [B, T]
            first = ok.to(torch.int8).argmax(-1)  # the first fitting draw (0 where none fits)
            fits = todo & ok.any(-1)
            pos[:, i] = torch.where(fits.unsqueeze(-1), cand[rows, first], pos[:, i])
            todo &= ~fits
            if not bool(todo.any()):
                break
        stuck |= todo
    if not bool(stuck.any()):
        return pos
    # the fallback: the lattice without jitter, moved inside the area around the root
    half = cfg.spawn_extent / 2
    c = root.clamp(half + r_m, cfg.area_size - half - r_m)
    return torch.where(stuck.view(B, 1, 1), _lattice(cfg, c, None), pos)


def obstacle_clearance(cfg: CoverageConfig) -> float:
    return cfg.obstacle_safe_distance + cfg.spawn_margin


def sample_obstacles(
    cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype, max_tries: int = 64,
    center: Tensor | None = None, uavs: Tensor | None = None,
) -> Tensor:
    """Obstacle centres `[batch, K, 2]` with clearance R_o + margin: outside the start
    layouts' bounding squares around `center [batch, 2]` (default: `spawn_center`), or,
    for `random_connected`, away from every UAV of `uavs [batch, N, 2]`."""
    k = cfg.n_obstacles
    if cfg.obstacle_positions is not None:
        fixed = torch.tensor(cfg.obstacle_positions, device=device, dtype=dtype).view(k, 2)
        return fixed.expand(batch, k, 2).clone()
    if k == 0:
        return torch.zeros(batch, 0, 2, device=device, dtype=dtype)
    if center is None:
        center = _fixed_center(cfg, batch, device, dtype)
    if cfg.spawn_layout == "random_connected":
        if uavs is None:
            raise ValueError("sample_obstacles: spawn_layout='random_connected' needs the UAV "
                             "start positions (uavs=[batch, N, 2])")
        return _obstacles_clear_of(cfg, uavs, gen, max_tries)
    need = obstacle_clearance(cfg)
    pos = _uniform((batch, k, 2), 0.0, cfg.area_size, gen, device, dtype)
    for _ in range(max_tries):
        bad = _square_clearance(pos, cfg, center) < need
        if not bool(bad.any()):
            return pos
        fresh = _uniform((batch, k, 2), 0.0, cfg.area_size, gen, device, dtype)
        pos = torch.where(bad.unsqueeze(-1), fresh, pos)
    # push any remaining offender radially out of the inflated square
    c = center.unsqueeze(1)
    bad = _square_clearance(pos, cfg, center) < need
    rel = pos - c
    scale = (cfg.spawn_extent / 2 + need + 1e-3) / rel.abs().amax(-1, keepdim=True).clamp_min(1e-6)
    return torch.where(bad.unsqueeze(-1), c + rel * scale.clamp_min(1.0), pos)


def _obstacles_clear_of(cfg: CoverageConfig, uavs: Tensor, gen: torch.Generator,
                        max_tries: int) -> Tensor:
    """Obstacles `[batch, K, 2]` uniform in the area, each `R_o + spawn_margin` from every
    UAV of `uavs [batch, N, 2]` (redrawn while not; `CoverageConfig` keeps the UAVs' discs
    under half the area, so a draw fails with probability < 1/2)."""
    B, k = uavs.shape[0], cfg.n_obstacles
    need = obstacle_clearance(cfg)

    def bad(p: Tensor) -> Tensor:
        dx = p[..., 0].unsqueeze(-1) - uavs[..., 0].unsqueeze(-2)
        dy = p[..., 1].unsqueeze(-1) - uavs[..., 1].unsqueeze(-2)
        return (dx * dx + dy * dy).amin(-1) < need * need  # [B, K]

    pos = _uniform((B, k, 2), 0.0, cfg.area_size, gen, uavs.device, uavs.dtype)
    for _ in range(max_tries):
        redo = bad(pos)
        if not bool(redo.any()):
            return pos
        fresh = _uniform((B, k, 2), 0.0, cfg.area_size, gen, uavs.device, uavs.dtype)
        pos = torch.where(redo.unsqueeze(-1), fresh, pos)
    # the last offenders go radially out of the team's enclosing disc around its centroid
    c = uavs.mean(1, keepdim=True)
    reach = (uavs - c).norm(dim=-1).amax(-1, keepdim=True).unsqueeze(-1)  # [B, 1, 1]
    rel = pos - c
    out = c + rel / rel.norm(dim=-1, keepdim=True).clamp_min(1e-6) * (reach + need + 1e-3)
    return torch.where(bad(pos).unsqueeze(-1), out, pos)


def sample_pois(cfg: CoverageConfig, batch: int, gen: torch.Generator, device, dtype,
                layout: str | None = None) -> Tensor:
    """PoI positions `[batch, M, 2]` for `layout` (default `cfg.poi_layout`).

    * `uniform`: uniform in `[margin, L - margin]^2` (the paper's setting).
    * `clustered`: three Gaussian clusters (std L/20) with uniform centres.
    * `scattered`: four tight groups near the four corners, far from each other and
      from the start (the spirit of Fig. 9).
    * `boundary`: uniform along a 1 m strip inside the border.
    * `mixed`: one of the four above per env, drawn uniformly from `gen`.
    """
    layout = cfg.poi_layout if layout is None else layout
    if layout == "mixed":
        which = torch.randint(0, len(POI_LAYOUTS), (batch,), generator=gen, device=device)
        draws = torch.stack([sample_pois(cfg, batch, gen, device, dtype, layout=name)
                             for name in POI_LAYOUTS])  # [layouts, batch, M, 2]
        return draws[which, torch.arange(batch, device=device)]
    m, L, lo = cfg.n_pois, cfg.area_size, cfg.poi_margin
    hi = L - lo
    if layout == "uniform":
        return _uniform((batch, m, 2), lo, hi, gen, device, dtype)
    if layout in ("clustered", "scattered"):
        if layout == "clustered":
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
