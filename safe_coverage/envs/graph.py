"""Batched communication-graph utilities: distances, adjacency, Laplacian, lambda_2.

Everything works on leading batch dimensions `[..., N, 2]` and never loops over the
batch in Python.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..shield.constraints.connectivity import graph_reachability

__all__ = [
    "squared_distance",
    "pairwise_distance",
    "adjacency",
    "laplacian",
    "algebraic_connectivity",
    "reachability",
    "component_labels",
    "is_connected",
    "DENSE_REACHABILITY_MAX",
    "min_connected_lambda2",
]


def squared_distance(x: Tensor, y: Tensor | None = None) -> Tensor:
    """Squared distances `[..., N, M]` between `x [..., N, 2]` and `y [..., M, 2]`.

    Computed per coordinate from differences (not the Gram trick), so it is exact to
    rounding at 0, and ~3x faster than reducing a `[..., N, M, 2]` difference tensor.
    """
    y = x if y is None else y
    dx = x[..., 0].unsqueeze(-1) - y[..., 0].unsqueeze(-2)
    dy = x[..., 1].unsqueeze(-1) - y[..., 1].unsqueeze(-2)
    return dx * dx + dy * dy


def pairwise_distance(x: Tensor, y: Tensor | None = None) -> Tensor:
    """Euclidean distances `[..., N, M]` between `x [..., N, 2]` and `y [..., M, 2]`."""
    return squared_distance(x, y).sqrt()


def adjacency(
    positions: Tensor, radius: float, weights: str = "binary", sqdist: Tensor | None = None
) -> Tensor:
    """Adjacency `[..., N, N]` of the disc graph `||x_i - x_j|| <= radius` (zero diagonal).

    Args:
        positions: `[..., N, 2]` agent positions [m].
        radius: communication radius R_c [m].
        weights: `"binary"` (a_ij = 1 on an edge) or `"linear"` (a_ij = 1 - d_ij / R_c,
            which decays to 0 at the range edge).
        sqdist: optional precomputed `squared_distance` of `positions`.
    """
    d2 = squared_distance(positions) if sqdist is None else sqdist
    n = positions.shape[-2]
    eye = torch.eye(n, dtype=torch.bool, device=positions.device)
    edge = (d2 <= radius * radius) & ~eye
    if weights == "binary":
        return edge.to(positions.dtype)
    if weights == "linear":
        return torch.where(edge, 1.0 - d2.sqrt() / radius, torch.zeros_like(d2))
    raise ValueError(f"weights={weights!r}; accepted values: 'binary', 'linear'")


def laplacian(adj: Tensor) -> Tensor:
    """Graph Laplacian `L = D - A` of a (weighted) adjacency `[..., N, N]`."""
    return torch.diag_embed(adj.sum(-1)) - adj


def algebraic_connectivity(adj: Tensor) -> Tensor:
    """lambda_2, the second smallest Laplacian eigenvalue (Fiedler value), `[...]`.

    lambda_2 > 0 if and only if the graph is connected. Clamped at 0 against rounding.
    """
    eig = torch.linalg.eigvalsh(laplacian(adj))
    return eig[..., 1].clamp_min(0.0)


DENSE_REACHABILITY_MAX = 64
"""Up to this many nodes `reachability` squares the adjacency (O(N^3) flops, no loop that
waits for the data); above it, it compares `component_labels` (O(N^2) per round)."""


def component_labels(adj: Tensor) -> Tensor:
    """The smallest node index of every node's connected component, int64 `[..., N]`.

    Min-label propagation over the edges `A > 0` with pointer jumping
    (`l_i <- l_{l_i}`), repeated until no label changes: exact, O(N^2) memory and work per
    round, rounds at most the graph's diameter.
    """
    n = adj.shape[-1]
    edge = adj > 0
    lead = adj.shape[:-2]
    labels = torch.arange(n, device=adj.device).expand(*lead, n).contiguous()
    big = torch.full((), n, dtype=labels.dtype, device=adj.device)
    while True:
        nbr = torch.where(edge, labels.unsqueeze(-2), big).amin(-1)
        new = torch.minimum(labels, nbr)
        new = torch.gather(new, -1, new)  # pointer jumping: a label's own label
        if torch.equal(new, labels):
            return labels
        labels = new


def reachability(adj: Tensor) -> Tensor:
    """Bool `[..., N, N]`: `True` where j is in i's connected component (i included).

    Computed by repeated squaring of `(A > 0) | I` (the shield's
    `safe_coverage.shield.constraints.connectivity.graph_reachability`) — exact, no
    eigenvalues — or, above `DENSE_REACHABILITY_MAX` nodes, from `component_labels` (the
    same answer).
    """
    if adj.shape[-1] > DENSE_REACHABILITY_MAX:
        labels = component_labels(adj)
        return labels.unsqueeze(-1) == labels.unsqueeze(-2)
    return graph_reachability(adj > 0)


def is_connected(adj: Tensor) -> Tensor:
    """Bool `[...]`: the graph is connected (every node reaches node 0)."""
    if adj.shape[-1] > DENSE_REACHABILITY_MAX:
        return (component_labels(adj) == 0).all(-1)
    return reachability(adj)[..., 0, :].all(-1)


def min_connected_lambda2(n: int) -> float:
    """Smallest lambda_2 of any connected *binary* graph on `n` nodes (the path graph).

    lambda_2(path_n) = 2 (1 - cos(pi / n)); used to skip eigenvalue computations when a
    threshold below it reduces "lambda_2 < threshold" to "disconnected".
    """
    if n < 2:
        return math.inf
    return 2.0 * (1.0 - math.cos(math.pi / n))
