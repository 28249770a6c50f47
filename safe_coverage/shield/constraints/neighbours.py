r"""The sparse pair structure: only the agent pairs (and agent-obstacle pairs) near enough to
matter, found per step by a radius search, `O(N k)` for `k` neighbours.

`PairIndex` lists all $N(N-1)/2$ pairs with dense index tensors (`O(N^3)` for the
triangles); it stays the structure of small teams (`pairs="dense"`). With
`pairs="exact"` or `"one_step"` a decentralized shield instead keeps, per agent `a`,
the slots `(a, o)` of the agents `o` within the search radius, padded to the batch's
largest count with a validity mask (`Neighbours`). Which pairs may be left out is a
theorem (docs/shield.md, "Which pairs the shield keeps"): every pairwise builder
declares the distance beyond which its row is provably irrelevant
(`ConstraintBuilder.cut_radius`), with the reach bound

$$
\rho = \max_i \text{reach}_i \;\ge\; \|u_i - u_{stop,i}\| ,
$$

which every point satisfying the speed and acceleration conditions obeys.

- `"exact"`: a row no admissible action can make active (the same QP answer, the same
  certificate verdict);
- `"one_step"`: a pair that one step cannot bring into contact (the barrier stays
  `>= 0` at the next state; the answer may move).

The search is a cell grid (cells of the search radius, agents sorted by cell, the nine
cells around each agent read with `searchsorted`): memory `O(N c)` for `c` agents per
cell, no `[N, N]` tensor. Small teams (`N <= GRID_MIN_AGENTS`) use the dense distance
matrix, which is faster there. The spanning forest on the slots is Boruvka's algorithm
(`spanning_forest_slots`), `O(N k log N)`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from .rows import sqnorm

__all__ = [
    "PAIR_RULES",
    "DENSE_MAX_AGENTS",
    "DENSE_REFUSE_AGENTS",
    "CRITICAL_MAX_AGENTS",
    "CUT_MARGIN",
    "Neighbours",
    "resolve_pairs",
    "check_pairs",
    "radius_search",
    "near_obstacles",
    "spanning_forest_slots",
]

#: Accepted values of the shield's `pairs` option.
PAIR_RULES = ("auto", "dense", "exact", "one_step")

#: `pairs="auto"`: the dense `PairIndex` up to this many agents (the paper's teams, bit-for-bit
#: as before), the exact cut above it (decentralized mode; joint mode takes `"exact"` when
#: asked for it).
DENSE_MAX_AGENTS = 64

#: `pairs="dense"` is refused above this many agents: its triangles `[P, N-2]` alone take
#: `N^3 / 2` indices (1 GB of int64 at 256 agents... 4 GB at 1024, and minutes to build).
DENSE_REFUSE_AGENTS = 256

#: The paper's critical-edge rule (Definition 1, Remark 2) reads every triangle of the team:
#: supported with the dense index only, up to this many agents.
CRITICAL_MAX_AGENTS = DENSE_MAX_AGENTS

#: Relative margin on the reach bound in the cut radii: covers the QP's row tightening
#: (`qp_tightening = 1e-9`) and rounding, so a cut row is strictly slack.
CUT_MARGIN = 1e-6

#: Below this many agents the radius search uses the dense distance matrix.
GRID_MIN_AGENTS = 128


def resolve_pairs(pairs: str, n_agents: int, mode: str) -> str:
    """The pair rule a shield of `n_agents` in `mode` uses: `"auto"` is `"dense"` up to
    `DENSE_MAX_AGENTS` agents and in joint mode, `"exact"` above it in decentralized mode."""
    if pairs not in PAIR_RULES:
        raise ValueError(f"pairs={pairs!r}; accepted values: {list(PAIR_RULES)}")
    if pairs != "auto":
        return pairs
    return "exact" if mode == "decentralized" and n_agents > DENSE_MAX_AGENTS else "dense"


def check_pairs(pairs: str, builders: Sequence, n_agents: int, mode: str) -> str:
    """Resolve and validate the pair rule for a shield (raises `ValueError` naming the
    option and the alternative); returns the resolved rule."""
    from .connectivity import ConnectivityBuilder  # local: connectivity imports this module

    rule = resolve_pairs(pairs, n_agents, mode)
    for b in builders:
        if (
            isinstance(b, ConnectivityBuilder)
            and b.edges == "critical"
            and (rule != "dense" or n_agents > CRITICAL_MAX_AGENTS)
        ):
            raise ValueError(
                f"connectivity_edges='critical' (the paper's critical robots and Remark 2's "
                f"triangles) reads every triangle of the team: supported with pairs='dense' up "
                f"to {CRITICAL_MAX_AGENTS} agents, got n_agents={n_agents}, pairs={pairs!r}; use "
                "connectivity_edges='mst' (the spanning-tree edges, N - 1 rows)"
            )
    if rule == "dense":
        if n_agents > DENSE_REFUSE_AGENTS:
            raise ValueError(
                f"pairs='dense' with n_agents={n_agents}: the dense pair index takes O(N^3) "
                f"memory (refused above {DENSE_REFUSE_AGENTS} agents); use pairs='exact' "
                "(either mode)"
            )
        return rule
    if mode not in ("decentralized", "joint"):
        raise ValueError(
            f"pairs={pairs!r} (the sparse pair structure) is implemented for "
            f"mode='decentralized' and mode='joint'; mode={mode!r} needs pairs='dense'"
        )
    if not any(b.bounds_reach() for b in builders):
        raise ValueError(
            f"pairs={pairs!r} needs a builder that bounds the input's reach (VelocityLimit or "
            "InputBound): the cut radius of a pair comes from it"
        )
    for b in builders:
        if b.coupling == "pair" and b.cut_radius(1.0, 1.0, rule) is None:
            raise ValueError(
                f"pairs={pairs!r}: {type(b).__name__} has no sparse form (cut_radius is None); "
                "use pairs='dense'"
            )
    return rule


@dataclass
class Neighbours:
    """The step's sparse pairs: per agent `a` the slots `(a, other[a, s])` within `radius`.

    Attributes:
        other: `[B, N, k]` int64, the other agent of each slot (the agent itself in
            padding slots).
        valid: `[B, N, k]` bool, the slot holds a pair within `radius`.
        diff: `[B, N, k, 2]` $\\xi_a - \\xi_o$ (padding: a fixed vector of length
            `2 radius`, so padded rows stay finite).
        dist2: `[B, N, k]` $\\|\\xi_a - \\xi_o\\|^2$ (padding: `4 radius^2`).
        radius: the search radius [m].
        rule: `"exact"` or `"one_step"`.
        reach: the reach bound $\\rho$ the cut radii were computed with.
        obstacle: `[B, N, k_o]` int64 obstacle index per agent slot (padding: 0).
        obstacle_valid: `[B, N, k_o]` bool.
        obstacle_radius: the agent-obstacle search radius [m].
        cuts: per builder id, its cut radius (for the rows it keeps).
    """

    other: Tensor
    valid: Tensor
    diff: Tensor
    dist2: Tensor
    radius: float
    rule: str
    reach: float
    obstacle: Tensor
    obstacle_valid: Tensor
    obstacle_radius: float
    cuts: dict[int, float] = field(default_factory=dict)

    @property
    def k(self) -> int:
        return self.other.shape[-1]

    def cut(self, builder) -> float:
        """The radius within which `builder` keeps its rows this step."""
        return self.cuts[id(builder)]

    @classmethod
    def search(
        cls,
        xi: Tensor,
        obstacles: Tensor,
        builders: Sequence,
        rule: str,
        reach: float,
        dt: float,
        *,
        joint: bool = False,
    ) -> Neighbours:
        """The structure for `xi [B, N, 2]`, `obstacles [B, K, 2]` and the builders' cut radii
        (`ConstraintBuilder.cut_radius(reach, dt, rule)`). `joint`: the search radius also
        covers every builder's `joint_search_radius` (the pairs a joint requirement reads,
        e.g. the predicted communication graph)."""
        cuts: dict[int, float] = {}
        radius, obstacle_radius = 0.0, 0.0
        for b in builders:
            r = b.cut_radius(reach, dt, rule)
            if r is None:
                continue
            cuts[id(b)] = r
            if b.coupling == "pair":
                radius = max(radius, r)
                if joint:
                    radius = max(radius, b.joint_search_radius(reach, dt) or 0.0)
            elif b.reads_obstacles:
                obstacle_radius = max(obstacle_radius, r)
        other, valid, diff, dist2 = radius_search(xi, radius)
        obs, obs_valid = near_obstacles(xi, obstacles, obstacle_radius)
        return cls(
            other, valid, diff, dist2, radius, rule, reach, obs, obs_valid, obstacle_radius, cuts
        )


def _compact(cand: Tensor, ok: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """`(other [B, N, k], valid)`: the candidates `cand [B, N, C]` where `ok`, sorted by
    index, padded to the largest count `k` with the agent itself."""
    B, N = cand.shape[:2]
    key = torch.where(ok, cand, n)
    k = int(ok.sum(-1).amax()) if ok.numel() else 0
    if key.shape[-1] == 0 or k == 0:
        e = torch.zeros(B, N, 0, dtype=torch.long, device=cand.device)
        return e, e.bool()
    key = key.sort(-1).values[..., :k]
    valid = key < n
    self_idx = torch.arange(N, device=cand.device).view(1, N, 1)
    return torch.where(valid, key, self_idx), valid


def radius_search(xi: Tensor, radius: float) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Every ordered pair `(a, o)`, `o != a`, with `||xi_a - xi_o|| <= radius`.

    Args:
        xi: `[B, N, 2]` finite positions [m].
        radius: the search radius [m].

    Returns:
        `(other, valid, diff, dist2)` as in `Neighbours`. Symmetric: `o` is a slot of `a`
        exactly when `a` is a slot of `o`.
    """
    B, N, _ = xi.shape
    dev = xi.device
    r2 = radius * radius
    if N <= 1 or radius <= 0:
        cand = torch.zeros(B, N, 0, dtype=torch.long, device=dev)
        ok = cand.bool()
    else:
        lo = xi.amin(1, keepdim=True)
        span = float((xi - lo).amax()) / radius
        if N <= GRID_MIN_AGENTS or not math.isfinite(span) or span > 2**20:
            d2 = sqnorm(xi.unsqueeze(2) - xi.unsqueeze(1))  # [B, N, N]
            eye = torch.eye(N, dtype=torch.bool, device=dev)
            ok = (d2 <= r2) & ~eye
            cand = torch.arange(N, device=dev).view(1, 1, N).expand(B, N, N)
        else:
            cand, ok = _grid_candidates(xi, lo, radius)
            other = xi.gather(1, cand.reshape(B, -1, 1).expand(-1, -1, 2)).reshape(*cand.shape, 2)
            self_idx = torch.arange(N, device=dev).view(1, N, 1)
            ok = ok & (cand != self_idx) & (sqnorm(xi.unsqueeze(2) - other) <= r2)
    other, valid = _compact(cand, ok, N)
    pts = xi.gather(1, other.reshape(B, -1, 1).expand(-1, -1, 2)).reshape(B, N, -1, 2)
    diff = xi.unsqueeze(2) - pts
    pad = torch.zeros_like(diff)
    pad[..., 0] = 2.0 * max(radius, 1.0)
    diff = torch.where(valid.unsqueeze(-1), diff, pad)
    return other, valid, diff, sqnorm(diff)


def _grid_candidates(xi: Tensor, lo: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """Candidates `[B, N, 9 c]` (and their mask) from the nine cells around each agent."""
    B, N, _ = xi.shape
    dev = xi.device
    cell = ((xi - lo) * (1.0 / radius)).floor().long() + 1  # >= 1: the -1 neighbour is >= 0
    width = int(cell[..., 0].amax()) + 2
    key = cell[..., 1] * width + cell[..., 0]  # [B, N]
    skey, order = key.sort(-1)
    offsets = torch.tensor(
        [dy * width + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=torch.long, device=dev
    )
    query = (key.unsqueeze(-1) + offsets).reshape(B, -1)  # [B, 9N]
    start = torch.searchsorted(skey, query, side="left")
    count = torch.searchsorted(skey, query, side="right") - start
    c = int(count.amax())
    pos = start.unsqueeze(-1) + torch.arange(c, device=dev)  # [B, 9N, c]
    ok = torch.arange(c, device=dev) < count.unsqueeze(-1)
    cand = order.gather(1, pos.clamp_max(N - 1).reshape(B, -1)).reshape(B, N, 9 * c)
    return cand, ok.reshape(B, N, 9 * c)


def near_obstacles(xi: Tensor, obstacles: Tensor, radius: float) -> tuple[Tensor, Tensor]:
    """`(index [B, N, k_o], valid)`: the finite obstacles within `radius` of each agent,
    in increasing index order, padded to the largest count.

    Few agents or obstacles: the distances `[B, N, K]`. Otherwise a cell grid of the
    radius, as `radius_search` (obstacles sorted by cell, the nine cells around each agent
    read with `searchsorted`): no `[N, K]` tensor, the same result.
    """
    B, N = xi.shape[:2]
    K = obstacles.shape[1]
    if K == 0 or radius <= 0:
        e = torch.zeros(B, N, 0, dtype=torch.long, device=xi.device)
        return e, e.bool()
    fin = torch.isfinite(obstacles).all(-1)  # [B, K]
    p = torch.where(fin.unsqueeze(-1), obstacles, torch.zeros_like(obstacles))
    r2 = radius * radius
    lo = xi.amin(1, keepdim=True)
    span = float((xi - lo).amax()) / radius
    if N <= GRID_MIN_AGENTS or K <= GRID_MIN_AGENTS or not math.isfinite(span) or span > 2**20:
        d2 = sqnorm(xi.unsqueeze(2) - p.unsqueeze(1))
        ok = fin.unsqueeze(1) & (d2 <= r2)
        cand = torch.arange(K, device=xi.device).view(1, 1, K).expand(B, N, K)
    else:
        cand, ok = _grid_obstacles(xi, p, fin, lo, radius)
        q = p.gather(1, cand.reshape(B, -1, 1).expand(-1, -1, 2)).reshape(*cand.shape, 2)
        ok = ok & (sqnorm(xi.unsqueeze(2) - q) <= r2)
    index, valid = _compact(cand, ok, K)
    return torch.where(valid, index, 0), valid


def _grid_obstacles(
    xi: Tensor, p: Tensor, fin: Tensor, lo: Tensor, radius: float
) -> tuple[Tensor, Tensor]:
    """Obstacle candidates `[B, N, 9 c]` (and their mask) from the nine cells around each
    agent; obstacles outside the agents' cells and their ring, or absent, are in none."""
    B, N, _ = xi.shape
    dev = xi.device
    cell = ((xi - lo) * (1.0 / radius)).floor().long() + 1  # >= 1: the -1 neighbour is >= 0
    width = int(cell[..., 0].amax()) + 2
    height = int(cell[..., 1].amax()) + 2
    key = cell[..., 1] * width + cell[..., 0]  # [B, N]
    oc = ((p - lo) * (1.0 / radius)).clamp(-2.0, float(max(width, height) + 1)).floor().long() + 1
    inside = fin & (oc[..., 0] >= 0) & (oc[..., 0] < width) & (oc[..., 1] >= 0)
    inside = inside & (oc[..., 1] < height)
    okey = torch.where(inside, oc[..., 1] * width + oc[..., 0], -1)  # -1: never queried
    skey, order = okey.sort(-1)
    offsets = torch.tensor(
        [dy * width + dx for dy in (-1, 0, 1) for dx in (-1, 0, 1)], dtype=torch.long, device=dev
    )
    query = (key.unsqueeze(-1) + offsets).reshape(B, -1)  # [B, 9N], all >= 0
    start = torch.searchsorted(skey, query, side="left")
    count = torch.searchsorted(skey, query, side="right") - start
    c = max(int(count.amax()), 1)
    pos = start.unsqueeze(-1) + torch.arange(c, device=dev)  # [B, 9N, c]
    ok = torch.arange(c, device=dev) < count.unsqueeze(-1)
    K = p.shape[1]
    cand = order.gather(1, pos.clamp_max(K - 1).reshape(B, -1)).reshape(B, N, 9 * c)
    return cand, ok.reshape(B, N, 9 * c)


def spanning_forest_slots(other: Tensor, edge: Tensor, dist2: Tensor) -> Tensor:
    """The minimum spanning forest of the graph whose edges are the slots `edge [B, N, k]`
    (symmetric), weighted by `dist2`, by Boruvka's algorithm; `[B, N, k]` bool, symmetric.

    Ties are broken by the pair `(min(a, o), max(a, o))`, so the forest is unique, and it
    equals `spanning_tree_edges` of the dense graph wherever the distances are distinct.
    Every round joins each component to its cheapest outgoing edge (the number of
    components with an outgoing edge at least halves): at most `ceil(log2 N) + 1` rounds,
    eager ones stop when no component has an outgoing edge left.
    """
    B, N, k = other.shape
    dev = other.device
    if N <= 1 or k == 0:
        return torch.zeros_like(edge)
    me = torch.arange(N, device=dev).view(1, N, 1).expand(B, N, k)
    lo, hi = torch.minimum(me, other), torch.maximum(me, other)
    # every undirected edge in the order (dist2, lo, hi), both directions alike: a
    # component's cheapest edge is the smallest dist2, then the smallest tie id
    w = torch.where(edge, dist2, math.inf)
    tie = lo * N + hi
    big = N * N
    comp = torch.arange(N, device=dev).expand(B, N).contiguous()
    chosen_slot = torch.zeros_like(edge)
    rounds = max(1, math.ceil(math.log2(N))) + 1
    flat_o = other.reshape(B, -1)
    ids = torch.arange(N, device=dev).expand(B, N)
    for _ in range(rounds):
        ca = comp.unsqueeze(-1).expand(B, N, k).reshape(B, -1)
        co = comp.gather(1, flat_o).reshape(B, N, k)
        out = edge & (ca.view(B, N, k) != co)
        rw = torch.where(out, w, math.inf).reshape(B, -1)
        best_w = torch.full((B, N), math.inf, dtype=w.dtype, device=dev)
        best_w.scatter_reduce_(1, ca, rw, "amin")
        cand = out & (rw == best_w.gather(1, ca)).view(B, N, k)
        rt = torch.where(cand, tie, big).reshape(B, -1)
        best_t = torch.full((B, N), big, dtype=torch.long, device=dev)
        best_t.scatter_reduce_(1, ca, rt, "amin")
        chosen = cand & (rt == best_t.gather(1, ca)).view(B, N, k)
        if not torch.compiler.is_compiling() and not bool(chosen.any()):
            break  # every component is closed: the forest is complete
        chosen_slot = chosen_slot | chosen
        parent = torch.full((B, N), -1, dtype=torch.long, device=dev)
        parent.scatter_reduce_(1, ca, torch.where(chosen, co, -1).reshape(B, -1), "amax")
        parent = torch.where(parent < 0, ids, parent)
        mutual = (parent.gather(1, parent) == ids) & (ids < parent)
        parent = torch.where(mutual, ids, parent)
        for _ in range(rounds):
            nxt = parent.gather(1, parent)
            if not torch.compiler.is_compiling() and torch.equal(nxt, parent):
                break
            parent = nxt
        comp = parent.gather(1, comp)
    # both directions of every chosen edge: the slot of `a` in the row of its other end
    b, a, slot = chosen_slot.nonzero(as_tuple=True)
    o = other[b, a, slot]
    back = (other[b, o] == a.unsqueeze(-1)) & edge[b, o]  # [M, k]: one slot each
    out = chosen_slot.clone()
    out[b, o, back.to(torch.int8).argmax(-1)] = True
    return out & edge
