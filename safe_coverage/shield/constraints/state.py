"""The batched state one shield step reads, and the index tensors of the agent pairs.

`ShieldState` holds the positions, velocities and obstacles of `B` environments
with `N` agents, the velocity-compensated positions $\\xi = x + \\Delta t\\, v$ (eq. 13)
and the stop action $u_{stop} = -v / \\Delta t$, and memoises what several builders
read (pair differences, distances). `PairIndex` lists the pairs `i < j` once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from safe_coverage.shield.dynamics import DoubleIntegrator

from .neighbours import Neighbours
from .rows import sqnorm

__all__ = ["PairIndex", "PairList", "ShieldState"]


class PairIndex:
    """Index tensors of the unordered agent pairs `i < j` for `n` agents.

    Attributes:
        i, j: `[P]` int64, the pairs in row-major order `(0,1), (0,2), ..., (N-2,N-1)`.
        incidence: `[P, N]` float, `+1` at `i`, `-1` at `j` (`u_i - u_j = D u`).
        slot_pair: `[N, N-1]` int64, for agent `a` and its `s`-th other agent, the pair.
        slot_sign: `[N, N-1]` float, `+1` if `a` is the pair's `i`, else `-1`.
        slot_other: `[N, N-1]` int64, the other agent of that pair.
        third_ik, third_jk: `[P, N-2]` int64, for pair `(i, j)` and every third agent
            `k`, the pairs `(i, k)` and `(j, k)` (triangles, Definition 1 / Remark 2).
    """

    def __init__(self, n: int, device: torch.device | str | None = None, dtype=torch.float64):
        self.n = int(n)
        ii, jj = torch.triu_indices(n, n, offset=1, device=device)
        self.i, self.j = ii.contiguous(), jj.contiguous()
        P = self.i.numel()
        inc = torch.zeros(P, n, dtype=dtype, device=device)
        ar = torch.arange(P, device=device)
        inc[ar, self.i] = 1.0
        inc[ar, self.j] = -1.0
        self.incidence = inc
        pair_id = torch.full((n, n), -1, dtype=torch.long, device=device)
        pair_id[self.i, self.j] = ar
        pair_id[self.j, self.i] = ar
        others = torch.tensor(
            [[b for b in range(n) if b != a] for a in range(n)], dtype=torch.long, device=device
        ).reshape(n, max(n - 1, 0))
        rows = torch.arange(n, device=device).unsqueeze(-1).expand_as(others)
        self.slot_other = others
        self.slot_pair = pair_id[rows, others] if n > 1 else others
        self.slot_sign = torch.where(rows < others, 1.0, -1.0).to(dtype)
        tri_ik, tri_jk = [], []
        for a, b in zip(self.i.tolist(), self.j.tolist()):
            ks = [k for k in range(n) if k not in (a, b)]
            tri_ik.append([int(pair_id[a, k]) for k in ks])
            tri_jk.append([int(pair_id[b, k]) for k in ks])
        self.third_ik = torch.tensor(tri_ik, dtype=torch.long, device=device).reshape(
            P, max(n - 2, 0)
        )
        self.third_jk = torch.tensor(tri_jk, dtype=torch.long, device=device).reshape(
            P, max(n - 2, 0)
        )

    @property
    def n_pairs(self) -> int:
        return self.i.numel()

    def tensors(self) -> dict[str, Tensor]:
        return {
            "i": self.i,
            "j": self.j,
            "incidence": self.incidence,
            "slot_pair": self.slot_pair,
            "slot_sign": self.slot_sign,
            "slot_other": self.slot_other,
            "third_ik": self.third_ik,
            "third_jk": self.third_jk,
        }

    @classmethod
    def from_tensors(cls, n: int, tensors: dict[str, Tensor]) -> PairIndex:
        self = cls.__new__(cls)
        self.n = int(n)
        for k, v in tensors.items():
            setattr(self, k, v)
        return self


class PairList:
    """The pairs `i < j` of a sparse step in joint mode: the union over the batch of the
    neighbour slots (`Neighbours`), in row-major order like `PairIndex`.

    Joint-mode builders read pairs through `ShieldState.pairwise`, `pair_diff`, `dist2`
    and `pairs_to_matrix`, which need `i` and `j` only; a pair of the list that is not a
    slot of some environment is a true pair there too (its rows are the dense ones).
    The per-agent slot tensors of `PairIndex` do not exist here (decentralized mode reads
    the slots themselves).

    Attributes:
        n: the number of agents.
        i, j: `[P]` int64, `i < j`.
    """

    def __init__(self, n: int, i: Tensor, j: Tensor) -> None:
        self.n, self.i, self.j = int(n), i, j

    @property
    def n_pairs(self) -> int:
        return self.i.numel()

    @classmethod
    def from_neighbours(cls, nb: Neighbours) -> PairList:
        """The slots `(a, other)` with `a < other` of any environment."""
        B, N, k = nb.other.shape
        me = torch.arange(N, device=nb.other.device).view(1, N, 1)
        key = torch.where(nb.valid & (me < nb.other), me * N + nb.other, -1)
        key = torch.unique(key.reshape(-1))  # sorted
        key = key[key >= 0]
        return cls(N, key // N, key % N)


_PAIR_CACHE: dict[tuple[int, str, torch.dtype], PairIndex] = {}


def _pair_index(n: int, device: torch.device, dtype: torch.dtype) -> PairIndex:
    key = (n, str(device), dtype)
    if key not in _PAIR_CACHE:
        _PAIR_CACHE[key] = PairIndex(n, device=device, dtype=dtype)
    return _PAIR_CACHE[key]


@dataclass
class ShieldState:
    """The batched state one shield step reads (all `float64` by default).

        Args:
            position: `[B, N, 2]` true positions $x_i$ [m].
            velocity: `[B, N, 2]` velocities $v_i$ [m/s].
            obstacles: `[B, K, 2]` obstacle centres (`K` may be 0; non-finite rows are
                absent obstacles).
            dynamics: the `DoubleIntegrator`.
            nominal: `[B, N, 2]` the (finite) nominal action, or `None`.
            pairs: the `PairIndex` for `N` (built and cached if `None`).
            reach: `[B, N]` (or a float) bound on `||u_i - u_stop_i||` that every point
                satisfying the QP rows obeys (the shield sets it from the builders'
                `ConstraintBuilder.reach`); `None`: unbounded.
            sparse: the pairs come from the sparse `Neighbours` structure (set as
                `neighbours` by the build stage, `pairs="exact"` / `"one_step"`): no dense
                `PairIndex` is built, and the per-agent slots are the neighbour slots.

        Attributes:
            xi: `[B, N, 2]` velocity-compensated positions (eq. 13).
            u_stop: `[B, N, 2]` the stop action `-v / dt`.
            cache: per-step memo for builders (tensors with a leading batch dim).

        Examples:
            >>> import torch
            >>> from safe_coverage.shield.dynamics import DoubleIntegrator
            >>> s = ShieldState(torch.rand(8, 4, 2), torch.zeros(8, 4, 2), torch.zeros(8, 0, 2),
            ...                 DoubleIntegrator(0.5, 1.0, 2.0))
            >>> s.pair_diff.shape  # xi_i - xi_j for the 6 pairs i < j
            torch.Size([8, 6, 2])
    """

    position: Tensor
    velocity: Tensor
    obstacles: Tensor
    dynamics: DoubleIntegrator
    nominal: Tensor | None = None
    pairs: PairIndex | None = None
    reach: Tensor | float | None = None
    cache: dict[str, Any] = field(default_factory=dict)
    sparse: bool = False

    def __post_init__(self) -> None:
        if self.position.dim() != 3 or self.position.shape[-1] != 2:
            raise ValueError(
                f"ShieldState.position must be [B, N, 2], got {tuple(self.position.shape)}"
            )
        if self.velocity.shape != self.position.shape:
            raise ValueError(
                f"ShieldState.velocity must have the shape of position {tuple(self.position.shape)}, "
                f"got {tuple(self.velocity.shape)}"
            )
        if (
            self.obstacles.dim() != 3
            or self.obstacles.shape[-1] != 2
            or (self.obstacles.shape[0] != self.position.shape[0])
        ):
            raise ValueError(
                f"ShieldState.obstacles must be [B, K, 2] with B={self.position.shape[0]}, "
                f"got {tuple(self.obstacles.shape)}"
            )
        self.neighbours: Neighbours | None = None
        if self.pairs is None and not self.sparse:
            self.pairs = _pair_index(self.n_agents, self.position.device, self.position.dtype)
        self.dt = self.dynamics.dt
        self.dt2 = self.dynamics.dt * self.dynamics.dt
        self.xi = self.dynamics.compensated(self.position, self.velocity)
        self.u_stop = self.dynamics.stop_action(self.velocity)

    # --- sizes -------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.position.shape[0]

    @property
    def n_agents(self) -> int:
        return self.position.shape[1]

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.position.dtype

    @property
    def device(self) -> torch.device:
        return self.position.device

    # --- prediction ----------------------------------------------------------------------
    def predict(self, u: Tensor) -> Tensor:
        """$\\xi_{k+1}(u)$, `[B, N, 2]`."""
        return self.dynamics.predict(self.xi, self.velocity, u)

    def _dense(self) -> PairIndex:
        if self.pairs is None:
            raise RuntimeError(
                "ShieldState: this step's pairs are the sparse neighbour slots (pairs='exact' "
                "or 'one_step'); the dense pair layout [B, P] exists with pairs='dense' only"
            )
        return self.pairs

    def pairwise(self, z: Tensor) -> Tensor:
        """`z_i - z_j` for every pair `i < j`: `[B, N, 2] -> [B, P, 2]`."""
        self._dense()
        return z.index_select(1, self.pairs.i) - z.index_select(1, self.pairs.j)

    def to_slots(self, values: Tensor) -> Tensor:
        """Pair values `[B, P, ...]` per agent and other agent: `[B, N, N-1, ...]`.

        Slot `(a, s)` holds the value of the pair of `a` and its `s`-th other agent
        (`PairIndex.slot_pair`); signs are not applied.
        """
        N = self.n_agents
        out = values.index_select(1, self._dense().slot_pair.reshape(-1))
        return out.reshape(values.shape[0], N, N - 1, *values.shape[2:])

    @property
    def slot_diff(self) -> Tensor:
        """$\\xi_a - \\xi_o$ for every agent `a` and other agent `o`, `[B, N, N-1, 2]`
        (sparse: per neighbour slot, `[B, N, k, 2]`)."""
        if self.neighbours is not None:
            return self.neighbours.diff

        def build() -> Tensor:
            B, N = self.batch_size, self.n_agents
            other = self.xi.index_select(1, self.pairs.slot_other.reshape(-1))
            return self.xi.unsqueeze(2) - other.reshape(B, N, N - 1, 2)

        return self.memo("slot_diff", build)

    @property
    def slot_dist2(self) -> Tensor:
        """Sparse: $\\|\\xi_a - \\xi_o\\|^2$ per neighbour slot, `[B, N, k]`."""
        return self.neighbours.dist2

    @property
    def slot_valid(self) -> Tensor:
        """Sparse: `[B, N, k]` bool, the slot holds a pair within the search radius."""
        return self.neighbours.valid

    def reach_bound(self) -> Tensor | float:
        """`reach` as `[B, N]` tensor or `math.inf` when unbounded."""
        return math.inf if self.reach is None else self.reach

    def memo(self, key: str, fn, owner: object | None = None):
        """`fn()` computed once per step and cached under `key`.

        A builder caching its own results passes itself as `owner` (and `id(owner)`
        in `key`): the entry holds the owner, so while the state lives no other object
        can take that id and read the entry.
        """
        entry = self.cache.get(key)
        if entry is None or entry[0] is not owner:
            entry = (owner, fn())
            self.cache[key] = entry
        return entry[1]

    @property
    def pair_diff(self) -> Tensor:
        """$\\xi_{ij} = \\xi_i - \\xi_j$, `[B, P, 2]`."""
        return self.memo("pair_diff", lambda: self.pairwise(self.xi))

    @property
    def pair_dist2(self) -> Tensor:
        """$\\|\\xi_{ij}\\|^2$, `[B, P]`."""
        return self.memo("pair_dist2", lambda: sqnorm(self.pair_diff))

    @property
    def pair_dist(self) -> Tensor:
        """$\\|\\xi_{ij}\\|$, `[B, P]`."""
        return self.memo("pair_dist", lambda: self.pair_dist2.sqrt())

    @property
    def dist2(self) -> Tensor:
        """$\\|\\xi_i - \\xi_j\\|^2$ as a full `[B, N, N]` matrix (diagonal 0; sparse pairs:
        `inf` for the pairs outside the list)."""

        def full() -> Tensor:
            B, N = self.batch_size, self.n_agents
            if self.sparse:  # pairs outside the list: no edge (their distance exceeds it)
                out = self.xi.new_full((B, N, N), math.inf)
                out.diagonal(dim1=1, dim2=2).zero_()
            else:
                out = self.xi.new_zeros(B, N, N)
            out[:, self.pairs.i, self.pairs.j] = self.pair_dist2
            out[:, self.pairs.j, self.pairs.i] = self.pair_dist2
            return out

        return self.memo("dist2", full)

    def pairs_to_matrix(self, values: Tensor, fill=0) -> Tensor:
        """Scatter `[B, P]` pair values into a symmetric `[B, N, N]` matrix."""
        B, N = values.shape[0], self.n_agents
        out = values.new_full((B, N, N), fill)
        out[:, self.pairs.i, self.pairs.j] = values
        out[:, self.pairs.j, self.pairs.i] = values
        return out
