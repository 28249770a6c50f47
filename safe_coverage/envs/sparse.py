"""The env's step for large teams: radius searches and k-d trees, no `[N, N]` or `[N, M]`.

Up to `DENSE_MAX_AGENTS` UAVs the env computes every UAV-UAV, UAV-PoI and UAV-obstacle
distance (the paper's teams, bit-for-bit as before). Above it every quantity of the step
comes from a neighbour structure instead, with the same answer:

- the sensing gain eq. (5)-(6): each UAV senses only the PoIs within `R_s` (the quality
  is 0 beyond), found by the cell grid of the shield's `near_obstacles`; the gains are
  scattered onto their PoIs (the same terms, added in another order than the dense sum
  over all N: equal to rounding);
- the safety flags, the collision penalty, the connectivity test and the local
  observation's UAV and obstacle slots: the shield's `radius_search` / `near_obstacles`
  within the largest radius each needs (`R_c`, `R_s`), then the dense code's comparisons on
  the slots;
- the unbounded nearest-neighbour queries, each uncovered PoI's nearest UAV (the distance
  term of eq. 25) and each UAV's `local_pois` nearest uncovered PoIs (the local
  observation): a `scipy.spatial.cKDTree` per env on the CPU, the distances recomputed in
  torch from the indices it returns, as the dense code computes them.

Every function takes batched tensors `[B, ...]`.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from ..shield.constraints.neighbours import near_obstacles, radius_search
from .observation import _nearest

__all__ = [
    "DENSE_MAX_AGENTS",
    "use_sparse",
    "uav_slots",
    "slot_components",
    "points_within",
    "sensing_gain",
    "nearest_distance",
    "nearest_uncovered",
    "nearest_slots",
]

#: Up to this many UAVs the env's step is the dense one (every pair, every UAV-PoI distance).
DENSE_MAX_AGENTS = 64


def use_sparse(n_agents: int) -> bool:
    """The env's step uses the neighbour structures (`n_agents > DENSE_MAX_AGENTS`)."""
    return n_agents > DENSE_MAX_AGENTS


def _sqdist(x: Tensor, p: Tensor) -> Tensor:
    """`||x - p||^2` over the last dim (size 2), computed as `squared_distance` does."""
    dx = x[..., 0] - p[..., 0]
    dy = x[..., 1] - p[..., 1]
    return dx * dx + dy * dy


def uav_slots(x: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """`(other [B, N, k], valid, dist2)`: every other UAV within `radius` of each UAV
    (`radius_search`; padding slots are invalid)."""
    other, valid, _, dist2 = radius_search(x, radius)
    return other, valid, dist2


def slot_components(other: Tensor, edge: Tensor) -> Tensor:
    """The smallest node index of every node's connected component, `[B, N]`, for the
    symmetric graph of the slots `edge [B, N, k]` (min-label propagation with pointer
    jumping over the slots, as `graph.component_labels` over the dense adjacency: the same
    labels, O(N k) per round)."""
    B, N, k = other.shape
    labels = torch.arange(N, device=other.device).expand(B, N).contiguous()
    if k == 0:
        return labels
    flat = other.reshape(B, -1)
    while True:
        nbr = torch.where(edge, labels.gather(1, flat).view(B, N, k), N).amin(-1)
        new = torch.minimum(labels, nbr)
        new = torch.gather(new, -1, new)
        if torch.equal(new, labels):
            return labels
        labels = new


def points_within(query: Tensor, points: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor]:
    """`(index [B, Q, k], valid, dist2)`: the `points [B, P, 2]` within `radius` of every
    `query [B, Q, 2]` (`near_obstacles`' cell grid), with their squared distances."""
    B, Q = query.shape[:2]
    index, valid = near_obstacles(query, points, radius)
    k = index.shape[-1]
    p = points.gather(1, index.reshape(B, -1, 1).expand(-1, -1, 2)).reshape(B, Q, k, 2)
    return index, valid, _sqdist(query.unsqueeze(2), p)


def sensing_gain(uav: Tensor, poi: Tensor, peak: float, radius: float) -> Tensor:
    """`sum_i P(x_i, p_j)` of eq. (5)-(6) per PoI, `[B, M]`, over the UAV-PoI pairs within
    `R_s` only (the others contribute exactly 0): `sensing_quality(...).sum(-2)` to
    rounding."""
    B, M = poi.shape[:2]
    index, valid, d2 = points_within(uav, poi, radius)  # [B, N, k]: the PoIs near each UAV
    q = torch.exp((d2 * (-1.0 / radius**2)).clamp_min(-1.0)).mul_(peak)
    q = q.masked_fill_(~valid | (d2 > radius**2), 0.0)
    return q.new_zeros(B, M).scatter_add_(1, index.reshape(B, -1), q.reshape(B, -1))


def _numpy(x: Tensor) -> np.ndarray:
    return x.detach().to("cpu", torch.float64).numpy()


def nearest_distance(query: Tensor, points: Tensor) -> Tensor:
    """`min_i ||q_j - x_i||`, `[B, Q]`: each query's distance to its nearest point (a
    k-d tree per env; the distance of the point it finds, computed in torch)."""
    B, Q = query.shape[:2]
    index = torch.empty(B, Q, dtype=torch.long)
    for b in range(B):
        _, j = cKDTree(_numpy(points[b])).query(_numpy(query[b]), k=1)
        index[b] = torch.from_numpy(np.asarray(j, dtype=np.int64).reshape(Q))
    index = index.to(query.device)
    p = points.gather(1, index.unsqueeze(-1).expand(-1, -1, 2))
    return _sqdist(query, p).sqrt()


def nearest_uncovered(uav: Tensor, poi: Tensor, uncovered: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """`(index [B, N, k], valid)`: each UAV's `k` nearest PoIs among the `uncovered [B, M]`
    ones, nearest first (a k-d tree of the uncovered PoIs per env); -1 on an empty slot."""
    B, N = uav.shape[:2]
    index = torch.full((B, N, k), -1, dtype=torch.long)
    if k:
        for b in range(B):
            u = uncovered[b].nonzero().squeeze(-1).cpu()
            kk = min(k, int(u.numel()))
            if kk == 0:
                continue
            _, j = cKDTree(_numpy(poi[b, u.to(poi.device)])).query(_numpy(uav[b]), k=kk)
            j = torch.from_numpy(np.asarray(j, dtype=np.int64).reshape(N, kk))
            index[b, :, :kk] = u[j]
    index = index.to(uav.device)
    return index, index >= 0


def nearest_slots(index: Tensor, valid: Tensor, dist2: Tensor, k: int,
                  within: float | None = None) -> tuple[Tensor, Tensor]:
    """The `k` nearest valid slots (within `within`), nearest first: `(index [B, N, k]` of
    the entity (-1: empty), `ok)`, as the dense `_nearest` over all entities."""
    j, ok = _nearest(dist2, k, within, ~valid)
    if index.shape[-1] == 0:
        return j, ok
    idx = index.gather(-1, j.clamp_min(0))
    return idx.masked_fill(~ok, -1), ok
