"""An independent safety referee: plain numpy geometry and breadth-first search.

Nothing here calls the package: the tests judge the env's flags and the shield's
outputs against these definitions of the paper's constraints (9)-(12) on the *true*
states, so an error made both in a barrier and in its margin (or in the env's flag)
cannot pass unnoticed.
"""

from __future__ import annotations

from collections import deque

import numpy as np


def as_np(x) -> np.ndarray:
    """A float64 numpy copy of a tensor or array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().double().numpy()
    return np.asarray(x, dtype=np.float64)


def min_pair_distance(pos) -> np.ndarray:
    """``[...]`` smallest distance between two different UAVs of ``pos [..., N, 2]``."""
    p = as_np(pos)
    n = p.shape[-2]
    best = np.full(p.shape[:-2], np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            d = p[..., i, :] - p[..., j, :]
            best = np.minimum(best, np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2))
    return best


def min_obstacle_distance(pos, obstacles) -> np.ndarray:
    """``[...]`` smallest UAV-obstacle-centre distance (``inf`` without obstacles; a
    non-finite obstacle row is absent)."""
    p, o = as_np(pos), as_np(obstacles)
    best = np.full(p.shape[:-2], np.inf)
    for i in range(p.shape[-2]):
        for k in range(o.shape[-2]):
            d = p[..., i, :] - o[..., k, :]
            best = np.fmin(best, np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2))
    return best


def connected(pos, comm_radius: float) -> np.ndarray:
    """``[...]`` bool: the disc graph ``||x_i - x_j|| <= R_c`` is connected (BFS from 0)."""
    p = as_np(pos)
    lead = p.shape[:-2]
    flat = p.reshape(-1, *p.shape[-2:])
    out = np.zeros(flat.shape[0], dtype=bool)
    for b, x in enumerate(flat):
        n = x.shape[0]
        seen = {0}
        todo = deque([0])
        while todo:
            i = todo.popleft()
            for j in range(n):
                if j not in seen and np.hypot(*(x[i] - x[j])) <= comm_radius:
                    seen.add(j)
                    todo.append(j)
        out[b] = len(seen) == n
    return out.reshape(lead)


def norms(vec) -> np.ndarray:
    """``[..., N]`` Euclidean norms of ``[..., N, 2]`` vectors."""
    v = as_np(vec)
    return np.sqrt(v[..., 0] ** 2 + v[..., 1] ** 2)


def min_pair_distance_between_steps(before, after) -> np.ndarray:
    """``[...]`` closest approach of two UAVs while both move on straight segments from
    ``before`` to ``after`` (``[..., N, 2]``), the motion of eq. (4) within one step."""
    p0, p1 = as_np(before), as_np(after)
    n = p0.shape[-2]
    best = np.full(p0.shape[:-2], np.inf)
    for i in range(n):
        for j in range(i + 1, n):
            r0 = p0[..., i, :] - p0[..., j, :]
            dr = (p1[..., i, :] - p1[..., j, :]) - r0
            dd = (dr**2).sum(-1)
            s = np.clip(-(r0 * dr).sum(-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
            r = r0 + s[..., None] * dr
            best = np.minimum(best, np.sqrt((r**2).sum(-1)))
    return best
