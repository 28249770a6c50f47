"""The paper's model as pure batched functions (Section III, IV-D).

Dynamics eq. (4), sensing eq. (5), effective coverage eq. (6), error eq. (7), the
velocity-compensated position eq. (13), rewards eq. (24)-(25) and the safety flags of
constraints (9)-(11). `CoverageEnv` composes them; tests and
the gradient baseline call them directly.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .config import CoverageConfig
from .graph import (
    adjacency,
    algebraic_connectivity,
    is_connected,
    min_connected_lambda2,
    squared_distance,
)

__all__ = [
    "clip_norm",
    "velocity_tracking_acceleration",
    "double_integrator_step",
    "compensated_position",
    "sensing_quality",
    "coverage_error",
    "coverage_reward",
    "distance_potential",
    "connectivity_penalty",
    "collision_penalty",
    "collision_flags",
]


def clip_norm(x: Tensor, max_norm: float) -> Tensor:
    """Scale every `[..., 2]` vector down to `||x|| <= max_norm` (unchanged if inside)."""
    n = x.norm(dim=-1, keepdim=True)
    return x * (max_norm / n.clamp_min(max_norm))


def velocity_tracking_acceleration(
    v_cmd: Tensor, v: Tensor, dt: float, v_max: float, u_max: float
) -> Tensor:
    """The acceleration that tracks a velocity command in one step.

    `u = clip(clip(v_cmd, v_max) - v) / dt, u_max)` (norm clips): with `u_max >= v_max/dt`
    and a reachable command, `v + dt u = v_cmd` exactly. Used by the gradient baseline
    and by actors that output a desired velocity (the paper's Section V-C).
    """
    return clip_norm((clip_norm(v_cmd, v_max) - v) / dt, u_max)


def double_integrator_step(
    x: Tensor, v: Tensor, u: Tensor, dt: float, v_max: float
) -> tuple[Tensor, Tensor]:
    """Eq. (4): `x' = x + dt v`, `v' = v + dt u`, with `||v'|| <= v_max` enforced.

    The speed bound is applied by radial scaling of `v'` (documented in docs/coverage.md).
    """
    return x + dt * v, clip_norm(v + dt * u, v_max)


def compensated_position(x: Tensor, v: Tensor, dt: float) -> Tensor:
    """Eq. (13): `xi = x + dt v`."""
    return x + dt * v


def sensing_quality(
    uav: Tensor, poi: Tensor, peak: float, radius: float, sqdist: Tensor | None = None
) -> Tensor:
    """Eq. (5): `P(x_i, p_j) = S_c exp(-d^2 / R_s^2)` for `d <= R_s`, else 0.

    Args:
        uav: `[..., N, 2]` UAV positions.
        poi: `[..., M, 2]` PoI positions.
        peak: S_c.
        radius: R_s [m].
        sqdist: optional precomputed `squared_distance(uav, poi)`.

    Returns:
        `[..., N, M]` sensing quality of every UAV at every PoI.
    """
    d2 = squared_distance(uav, poi) if sqdist is None else sqdist
    # the exponent is >= -1 wherever the value is kept (d <= R_s); clamping it there
    # avoids exp's underflow to subnormals far away, which cost ~90x on this CPU
    # (1.27 ms against 0.014 ms for [1024, 4, 20] float32)
    q = torch.exp((d2 * (-1.0 / radius**2)).clamp_min(-1.0)).mul_(peak)
    return q.masked_fill_(d2 > radius**2, 0.0)


def coverage_error(coverage: Tensor, target: float) -> Tensor:
    """Eq. (7): `e = sum_j max(0, C* - Gamma_N(p_j))`, `[...]` from `[..., M]`."""
    return (target - coverage).clamp_min(0.0).sum(-1)


def distance_potential(cfg: CoverageConfig, uav_poi_sqdist: Tensor | None, covered: Tensor,
                       nearest: Tensor | None = None) -> Tensor:
    """`Phi = -R^d sum_{j uncovered} min_i ||x_i - p_j||`, `[B]` (eq. 25's distance term).

    `nearest [B, M]`: the distances `min_i ||x_i - p_j||` if already known (then
    `uav_poi_sqdist` is not read)."""
    if nearest is None:
        nearest = uav_poi_sqdist.amin(-2).sqrt()  # [B, M]
    return -cfg.reward_distance * torch.where(covered, torch.zeros_like(nearest), nearest).sum(-1)


def coverage_reward(
    cfg: CoverageConfig, uav_poi_sqdist: Tensor | None, covered: Tensor, newly_covered: Tensor,
    potential_before: Tensor | None = None, nearest: Tensor | None = None,
) -> Tensor:
    """Eq. (25), the team's coverage reward R^cov (the same for every UAV), `[B]`.

    `R^a [all covered] + R^s (|M(t_k)| - |M(t_{k-1})|) - R^d sum_{j uncovered} min_i ||x_i - p_j||`

    With `cfg.reward_distance_form == "potential"` the distance term is
    `gamma Phi(s_k) - Phi(s_{k-1})` (`distance_potential`, `Phi(s_k) = 0` when every
    PoI is covered; `gamma = cfg.reward_shaping_gamma`).

    Args:
        uav_poi_sqdist: `[B, N, M]` squared UAV-PoI distances at t_k.
        covered: `[B, M]` bool, Gamma_N(p_j, t_k) >= C*.
        newly_covered: `[B]` number of PoIs covered during this step.
        potential_before: `[B]` `Phi(s_{k-1})` (needed by the potential form).
        nearest: `[B, M]` each PoI's distance to its nearest UAV, if already known (then
            `uav_poi_sqdist` is not read).
    """
    phi = distance_potential(cfg, uav_poi_sqdist, covered, nearest)
    complete = covered.all(-1).to(phi.dtype)
    if cfg.reward_distance_form == "potential":
        if potential_before is None:
            raise ValueError("coverage_reward: the potential form needs potential_before")
        distance_term = cfg.reward_shaping_gamma * phi * (1 - complete) - potential_before
    else:
        distance_term = phi
    return cfg.reward_complete * complete + cfg.reward_poi * newly_covered.to(phi.dtype) \
        + distance_term


def connectivity_penalty(
    cfg: CoverageConfig, xi: Tensor, sqdist: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """R^con on the velocity-compensated graph: `-R^c` if `lambda_2(xi) < eps + eta`.

    lambda_2 is that of the graph with radius `R_c - delta`
    (`cfg.connectivity_radius_buffer`; 0: the communication graph itself). Returns `(penalty [B], low [B] bool)`. For binary weights and a threshold at or
    below the smallest lambda_2 of any connected graph on N nodes (the path graph's
    `2(1 - cos(pi/N))`), "lambda_2 < threshold" is exactly "disconnected", so the
    eigenvalues are skipped and connectivity is tested exactly by reachability.
    """
    radius = cfg.comm_radius - cfg.connectivity_radius_buffer
    adj = adjacency(xi, radius, cfg.laplacian_weights, sqdist=sqdist)
    threshold = cfg.connectivity_threshold + cfg.connectivity_buffer
    if cfg.laplacian_weights == "binary" and threshold <= min_connected_lambda2(xi.shape[-2]):
        low = ~is_connected(adj)
    else:
        low = algebraic_connectivity(adj) < threshold
    return -cfg.penalty_connectivity * low.to(xi.dtype), low


def _off_diagonal(d2: Tensor) -> Tensor:
    n = d2.shape[-1]
    return ~torch.eye(n, dtype=torch.bool, device=d2.device)


def collision_penalty(cfg: CoverageConfig, xi_sqdist: Tensor, xi_obstacle_sqdist: Tensor) -> Tensor:
    """R^col = R^uav + R^obs per UAV, `[B, N]`, on velocity-compensated positions.

    Every neighbour with `||xi_ij|| < 2 R_m + psi` and every obstacle with
    `||xi_i - p_l|| < R_o + psi` costs `R^o` (a violation below the hard distance
    costs the same; the shield keeps the trained system out of it).

    Args:
        xi_sqdist: `[B, N, N]` squared distances between compensated positions.
        xi_obstacle_sqdist: `[B, N, K]` squared distances to the obstacles.
    """
    near = (xi_sqdist < (2 * cfg.uav_radius + cfg.collision_buffer) ** 2) & _off_diagonal(xi_sqdist)
    count = near.sum(-1)
    if xi_obstacle_sqdist.shape[-1]:
        limit = (cfg.obstacle_safe_distance + cfg.collision_buffer) ** 2
        count = count + (xi_obstacle_sqdist < limit).sum(-1)
    return -cfg.penalty_collision * count.to(xi_sqdist.dtype)


def collision_flags(cfg: CoverageConfig, sqdist: Tensor, obstacle_sqdist: Tensor) -> Tensor:
    """Constraints (10)-(11) violated on true positions: bool `[B]`.

    Args:
        sqdist: `[B, N, N]` squared UAV-UAV distances.
        obstacle_sqdist: `[B, N, K]` squared UAV-obstacle distances.
    """
    hit = ((sqdist < (2 * cfg.uav_radius) ** 2) & _off_diagonal(sqdist)).flatten(-2).any(-1)
    if obstacle_sqdist.shape[-1]:
        hit = hit | (obstacle_sqdist < cfg.obstacle_safe_distance**2).flatten(-2).any(-1)
    return hit
