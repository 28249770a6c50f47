r"""Assignment controllers: every UAV flies at full speed to the uncovered PoI it is assigned.

Both controllers re-plan every step from the true state. UAV `i` is charged, for PoI
`j`, the cost

$$
c_{ij} = \|x_i - p_j\| + w_{coh}\, \|p_j - \bar x\| + w_{tour}\, L_j,
\qquad \bar x = \frac{1}{N}\sum_i x_i ,
$$

the distance to fly plus a cohesion term that prefers PoIs near the team's centroid
(a team that spreads out is held back by the connectivity barrier of a shield, so
PoIs the team can reach together are worth more) and an optional tour term (`tour`,
default 0): $L_j$ is the distance along a short open path from $\bar x$ through every
uncovered PoI up to PoI $j$ (`tour_lengths`: nearest neighbour, then 2-opt), so that
PoIs early on the team's route come first and no PoI is left behind for the end of the
episode. Only uncovered PoIs (`Gamma_N(p_j) < C*`) take part.

* `GreedyAssignmentPolicy` assigns the cheapest (UAV, PoI) pair, removes both, and
  repeats until every UAV has a PoI (sequential greedy matching, batched over envs).
* `HungarianAssignmentPolicy` solves the linear assignment problem
  $\min \sum_i c_{i\sigma(i)}$ exactly (`scipy.optimize.linear_sum_assignment`, one
  small problem per env).

A UAV left without a PoI (fewer uncovered PoIs than UAVs) heads for its nearest
uncovered PoI; when every PoI is covered it stops. The velocity command has speed
`min(v_max, d / dt)` (it arrives and hovers) along the direction

$$
u_i \propto \hat e_i + s \sum_k w_k\, m_k(i), \qquad \hat e_i = \frac{t_i - x_i}{\|t_i - x_i\|},
$$

the unit vector to the target $t_i$ bent by the motion terms $m_k$ of `MOTION_TERMS`
(weights `centroid_pull`, `consensus`; all zero by default: straight at the target;
$s$ = `MOTION_SCALE`). It is tracked by the acceleration `u = clip((v_cmd - v) / dt, u_max)`.
Neither controller looks at connectivity or collisions: put a shield (`CBFShield`)
behind them for safety. The motion terms act where a team behind the shield loses time:
when the targets pull the UAVs apart, the connectivity barrier brakes them, and headings
kept closer together keep the team at speed.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from ..envs.config import CoverageConfig
from ..envs.model import velocity_tracking_acceleration
from .matching import greedy_assignment

__all__ = [
    "HUNGARIAN_MAX_AGENTS",
    "MOTION_SCALE",
    "MOTION_TERMS",
    "TOUR_MAX_POIS",
    "AssignmentPolicy",
    "GreedyAssignmentPolicy",
    "HungarianAssignmentPolicy",
    "greedy_assignment",
    "hungarian_assignment",
    "tour_lengths",
]

_INF = float("inf")

HUNGARIAN_MAX_AGENTS = 256
"""The largest team `HungarianAssignmentPolicy` takes (`linear_sum_assignment` is
`O(N^2 M)`; see docs/controllers.md for its cost against `N`)."""

TOUR_MAX_POIS = 320
"""The most PoIs the tour term (`tour > 0`) takes (its 2-opt rounds are `O(M^2)` each,
up to `2 M` of them)."""

MOTION_TERMS: dict[str, str] = {
    "centroid_pull": r"$(\bar x - x_i) / R_c$, towards the team centroid",
    "consensus": r"$\frac{1}{N'} \sum_{l} \hat e_l - \hat e_i$ (over the $N'$ UAVs with a "
                 r"target), towards the team's mean heading",
}
"""The motion terms $m_k(i)$ by name (dimensionless vectors), with their definitions."""

MOTION_SCALE = 0.1
r"""$s$: the direction is $\hat e_i + s \sum_k w_k m_k(i)$, so that a motion weight of a
few units, like a cohesion or cost weight, is a moderate bend."""


class AssignmentPolicy(TensorDictModuleBase):
    """Base of the assignment controllers: costs, targets and the velocity command.

    Subclasses implement `assign`, which maps the cost `[B, N, M]` (`inf` for covered
    PoIs) to the PoI index `[B, N]` of every UAV (`-1`: none assigned).

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        cohesion: the weight $w_{coh}$ of the PoI's distance to the team centroid
            (`>= 0`; `0` is plain nearest-PoI assignment).
        tour: the weight $w_{tour}$ of the PoI's position $L_j$ on the team's tour
            (`>= 0`; `0`: no tour is computed).
        centroid_pull: the weight of the motion term `centroid_pull` (finite).
        consensus: the weight of the motion term `consensus` (finite).
        action_key: where the acceleration is written.
    """

    def __init__(
        self,
        config: CoverageConfig,
        *,
        cohesion: float = 10.0,
        tour: float = 0.0,
        centroid_pull: float = 0.0,
        consensus: float = 0.0,
        action_key: tuple[str, ...] = ("agents", "action"),
    ) -> None:
        super().__init__()
        if not isinstance(config, CoverageConfig):
            raise TypeError(f"config must be a CoverageConfig, got {type(config).__name__}")
        if config.action_type != "continuous":
            raise ValueError(
                f"{type(self).__name__} needs CoverageConfig.action_type='continuous', "
                f"got {config.action_type!r}"
            )
        for name, w in (("cohesion", cohesion), ("tour", tour)):
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not (0 <= w < _INF):
                raise ValueError(f"{name}={w!r}: must be a finite number >= 0")
        cohesion, tour = float(cohesion), float(tour)
        if tour and config.n_pois > TOUR_MAX_POIS:
            raise ValueError(f"tour={tour!r}: the tour term takes at most {TOUR_MAX_POIS} PoIs "
                             f"(n_pois={config.n_pois}); use tour=0")
        motion = {"centroid_pull": centroid_pull, "consensus": consensus}
        for name, w in motion.items():
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
                raise ValueError(f"{name}={w!r}: must be a finite number")
        self.config = config
        self.cohesion = cohesion
        self.tour = tour
        # the motion terms the rule applies: the nonzero ones, in the order of MOTION_TERMS
        self.motion_terms = tuple(k for k in MOTION_TERMS if motion[k] != 0)
        self.register_buffer("_motion_weights", torch.tensor(
            [float(motion[k]) for k in self.motion_terms], dtype=torch.float64),
            persistent=False)
        self.action_key = action_key
        self.in_keys = [("agents", "position"), ("agents", "velocity"), "poi_position",
                        "poi_coverage"]
        self.out_keys = [action_key]

    def cost(self, x: Tensor, poi: Tensor, coverage: Tensor, dist: Tensor | None = None) -> Tensor:
        """`c_ij` as `[B, N, M]`, `inf` where PoI `j` is already covered (`dist`: an
        optional precomputed `torch.cdist(x, poi)`)."""
        dist = torch.cdist(x, poi) if dist is None else dist  # [B,N,M]
        centroid = x.mean(-2, keepdim=True)  # [B,1,2]
        cohesion = torch.cdist(centroid, poi)  # [B,1,M]
        c = dist + self.cohesion * cohesion
        uncovered = coverage < self.config.coverage_target
        if self.tour:
            c = c + self.tour * tour_term(x, poi, uncovered)
        return c.masked_fill_(~uncovered.unsqueeze(1), _INF)

    def assign(self, cost: Tensor) -> Tensor:
        """PoI index `[B, N]` per UAV (`-1`: no PoI left for it)."""
        raise NotImplementedError

    def targets(self, x: Tensor, poi: Tensor, coverage: Tensor) -> tuple[Tensor, Tensor]:
        """Target point `[B, N, 2]` of every UAV and whether it has one `[B, N]`."""
        dist = torch.cdist(x, poi)
        cost = self.cost(x, poi, coverage, dist)
        return self.targets_from(self.assign(cost), cost, dist, poi)

    def targets_from(self, idx: Tensor, cost: Tensor, dist: Tensor, poi: Tensor
                     ) -> tuple[Tensor, Tensor]:
        """`targets` from an assignment `idx [B, N]` of the cost `[B, N, M]`: a UAV
        without a PoI (`-1`) heads for its nearest uncovered PoI, claimed or not."""
        # a UAV whose assigned entry is finite has a PoI; only the others need their row
        safe = idx.clamp_min(0).unsqueeze(-1)
        done = (idx >= 0) & ~torch.isinf(cost.gather(-1, safe).squeeze(-1)) \
            & torch.isfinite(dist.gather(-1, safe).squeeze(-1))
        has_any = done.clone()
        rest = (~done).nonzero(as_tuple=True)
        if rest[0].numel():
            d = cost[rest].isinf().logical_not().logical_and(dist[rest].isfinite())
            d = torch.where(d, dist[rest], torch.full_like(dist[rest], _INF))
            has_any[rest] = torch.isfinite(d).any(-1)
            idx = idx.clone()
            idx[rest] = torch.where(idx[rest] >= 0, idx[rest], d.argmin(-1))
        target = torch.gather(poi, 1, idx.unsqueeze(-1).expand(*idx.shape, 2))
        return target, has_any

    def velocity_command(self, x: Tensor, poi: Tensor, coverage: Tensor) -> Tensor:
        """`[B, N, 2]`: to the target at `min(v_max, d / dt)` (`steer`); zero with none."""
        return self.steer(x, *self.targets(x, poi, coverage))

    def _heading_and_speed(self, x: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
        """The unit vector to `target` `[B, N, 2]` (zero at it) and the speed
        `min(v_max, d / dt)` `[B, N, 1]`."""
        delta = target - x
        d = delta.norm(dim=-1, keepdim=True)
        return delta / d.clamp_min(1e-9), torch.clamp(d / self.config.dt, max=self.config.v_max)

    def velocity_towards(self, x: Tensor, target: Tensor, has: Tensor) -> Tensor:
        """`[B, N, 2]`: the velocity command straight at `target` (`targets`' output)."""
        heading, speed = self._heading_and_speed(x, target)
        v = heading * speed
        return torch.where(has.unsqueeze(-1), v, torch.zeros_like(v))

    def motion_weights(self) -> Tensor:
        """The weights `[K]` of `motion_terms`."""
        return self._motion_weights

    def motion_tensor(self, x: Tensor, heading: Tensor, has: Tensor,
                      names: tuple[str, ...]) -> Tensor:
        """The motion terms `names` `[B, N, 2, K]` from the positions, the unit headings
        to the targets `[B, N, 2]` and whether a UAV has a target `[B, N]`."""
        terms = []
        for name in names:
            if name == "centroid_pull":
                terms.append((x.mean(-2, keepdim=True) - x) / self.config.comm_radius)
            else:  # consensus
                e = heading * has.unsqueeze(-1)
                n = has.sum(-1, keepdim=True).clamp_min(1).unsqueeze(-1)
                terms.append((e.sum(-2, keepdim=True) / n - e) * has.unsqueeze(-1))
        return torch.stack(terms, -1)

    def steer(self, x: Tensor, target: Tensor, has: Tensor, weights: Tensor | None = None,
              names: tuple[str, ...] | None = None) -> Tensor:
        r"""`[B, N, 2]`: the velocity command to `target` along $\hat e_i + s \sum_k
        w_k m_k(i)$ at `min(v_max, d / dt)`; `weights` `[K]` or per env `[B, K]` of the
        motion terms `names` (default: the rule's own). Without motion terms it is
        `velocity_towards`; a bend that cancels the heading leaves the UAV where it is."""
        if weights is None:
            weights, names = self.motion_weights(), self.motion_terms
        if not names:
            return self.velocity_towards(x, target, has)
        heading, speed = self._heading_and_speed(x, target)
        w = weights.to(x.dtype)
        w = w.view(-1, 1, 1, w.shape[-1]) if w.dim() == 2 else w
        u = heading + MOTION_SCALE * (self.motion_tensor(x, heading, has, names) * w).sum(-1)
        n = u.norm(dim=-1, keepdim=True)
        v = torch.where(n > 1e-9, u / n.clamp_min(1e-9), torch.zeros_like(u)) * speed
        return torch.where(has.unsqueeze(-1), v, torch.zeros_like(v))

    def command(self, tensordict: TensorDictBase) -> tuple[Tensor, Tensor]:
        """The velocity command and the acceleration that tracks it, both `[B, N, 2]`,
        from the true-state keys of `tensordict` (what an imitation learner copies)."""
        cfg = self.config
        x = tensordict.get(("agents", "position"))
        v_cmd = self.velocity_command(x, tensordict.get("poi_position"),
                                      tensordict.get("poi_coverage"))
        u = velocity_tracking_acceleration(v_cmd, tensordict.get(("agents", "velocity")),
                                           cfg.dt, cfg.v_max, cfg.u_max)
        return v_cmd.to(x.dtype), u.to(x.dtype)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set(self.action_key, self.command(tensordict)[1])
        return tensordict


class GreedyAssignmentPolicy(AssignmentPolicy):
    """Sequential greedy matching: the cheapest (UAV, PoI) pair first, batched over envs.

    `greedy_assignment`: rounds of locally dominant pairs, the same matching as `N`
    rounds of one `argmin` over `[B, N * M]`; no Python loop over envs.

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        candidates: `None` (default): every UAV may take every uncovered PoI (the exact
            rule). An integer `k >= 1`: UAV `i` may take only its `k` nearest uncovered
            PoIs (an approximation for large teams; a UAV left unmatched heads for its
            nearest uncovered PoI, as in the exact rule).
        **kwargs: the weights and keys of `AssignmentPolicy`.

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> GreedyAssignmentPolicy(env.config)(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def __init__(self, config: CoverageConfig, *, candidates: int | None = None,
                 cohesion: float = 10.0, tour: float = 0.0, centroid_pull: float = 0.0,
                 consensus: float = 0.0,
                 action_key: tuple[str, ...] = ("agents", "action")) -> None:
        super().__init__(config, cohesion=cohesion, tour=tour, centroid_pull=centroid_pull,
                         consensus=consensus, action_key=action_key)
        if candidates is not None and (isinstance(candidates, bool) or not isinstance(
                candidates, int) or candidates < 1):
            raise ValueError(f"candidates={candidates!r}: must be None or an integer >= 1")
        self.candidates = candidates

    def cost(self, x: Tensor, poi: Tensor, coverage: Tensor, dist: Tensor | None = None) -> Tensor:
        """`AssignmentPolicy.cost`, and with `candidates = k` also `inf` beyond each UAV's
        `k` nearest uncovered PoIs."""
        k = self.candidates
        if k is None or k >= poi.shape[-2]:
            return super().cost(x, poi, coverage, dist)
        dist = torch.cdist(x, poi) if dist is None else dist
        uncovered = (coverage < self.config.coverage_target).unsqueeze(1)  # [B,1,M]
        near = dist.masked_fill(~uncovered, _INF).topk(k, dim=-1, largest=False).indices
        c = dist.gather(-1, near) + self.cohesion * torch.cdist(
            x.mean(-2, keepdim=True), poi).expand_as(dist).gather(-1, near)
        if self.tour:
            c = c + self.tour * tour_term(x, poi, uncovered.squeeze(1)).expand_as(
                dist).gather(-1, near)
        c = c.masked_fill_(~uncovered.expand_as(dist).gather(-1, near), _INF)
        return torch.full_like(dist, _INF).scatter_(-1, near, c)

    def assign(self, cost: Tensor) -> Tensor:
        return greedy_assignment(cost)


class HungarianAssignmentPolicy(AssignmentPolicy):
    """The optimal assignment of UAVs to uncovered PoIs (Kuhn-Munkres), per env.

    Uses `scipy.optimize.linear_sum_assignment` on each env's `N x M_uncovered` cost
    (a Python loop over envs, on the CPU). Teams above `HUNGARIAN_MAX_AGENTS` UAVs are
    refused (use `GreedyAssignmentPolicy`).

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> HungarianAssignmentPolicy(env.config)(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def __init__(self, config: CoverageConfig, *, cohesion: float = 10.0, tour: float = 0.0,
                 centroid_pull: float = 0.0, consensus: float = 0.0,
                 action_key: tuple[str, ...] = ("agents", "action")) -> None:
        if isinstance(config, CoverageConfig) and config.n_agents > HUNGARIAN_MAX_AGENTS:
            raise ValueError(f"hungarian takes at most {HUNGARIAN_MAX_AGENTS} UAVs "
                             f"(n_agents={config.n_agents}); use greedy")
        super().__init__(config, cohesion=cohesion, tour=tour, centroid_pull=centroid_pull,
                         consensus=consensus, action_key=action_key)

    def assign(self, cost: Tensor) -> Tensor:
        return hungarian_assignment(cost)


def hungarian_assignment(cost: Tensor) -> Tensor:
    """The optimal assignment of a cost `[B, N, M]` over its finite columns
    (`scipy.optimize.linear_sum_assignment` per env, on the CPU); PoI index `[B, N]`
    (`-1`: no PoI left for that UAV)."""
    B, N, _ = cost.shape
    c = cost.detach().to("cpu", torch.float64).numpy()
    free = np.isfinite(c[:, 0, :])  # covered PoIs are inf for every UAV
    out = np.full((B, N), -1, dtype=np.int64)
    for b in range(B):
        cols = np.flatnonzero(free[b])
        if cols.size:
            r, k = linear_sum_assignment(c[b][:, cols])
            out[b, r] = cols[k]
    return torch.from_numpy(out).to(cost.device)


def tour_term(x: Tensor, poi: Tensor, uncovered: Tensor) -> Tensor:
    """$L_j$ `[B, 1, M]` of the tour from the team centroid of `x [B, N, 2]`
    (`tour_lengths`), `0` for covered PoIs (finite everywhere)."""
    length = tour_lengths(x.mean(-2), poi, uncovered)
    return torch.where(uncovered, length, torch.zeros_like(length)).unsqueeze(1)


def tour_lengths(start: Tensor, poi: Tensor, uncovered: Tensor, max_rounds: int | None = None
                 ) -> Tensor:
    r"""How far along a short open path from `start` through the uncovered PoIs each PoI lies.

    The path starts at `start` and visits every uncovered PoI once, without returning
    (an open travelling-salesman path): built by nearest neighbour from `start`, then
    shortened by 2-opt (the best segment reversal of each env per round, batched over the
    envs, until no reversal shortens any env's path or after `max_rounds` rounds, default
    `2 M`). $L_j$ is the path's length from `start` to PoI `j`.

    Args:
        start: `[B, 2]`, where the path starts (e.g. the team centroid).
        poi: `[B, M, 2]` PoI positions.
        uncovered: `[B, M]` bool, the PoIs the path visits.
        max_rounds: the most 2-opt rounds (`>= 0`).

    Returns:
        `[B, M]`: $L_j$ for the uncovered PoIs, `inf` for the others (same dtype and
        device as `poi`).

    Examples:
        >>> start = torch.zeros(1, 2)
        >>> poi = torch.tensor([[[3.0, 0.0], [1.0, 0.0], [2.0, 0.0]]])
        >>> tour_lengths(start, poi, torch.ones(1, 3, dtype=torch.bool))
        tensor([[3., 1., 2.]])
    """
    B, M, _ = poi.shape
    dev = poi.device
    nodes = torch.cat([start.to(poi.dtype).unsqueeze(1), poi], 1)  # node 0 is the start
    D = torch.cdist(nodes, nodes)  # [B, M+1, M+1]
    K = uncovered.sum(-1)  # path positions 1..K are the uncovered PoIs
    rows = torch.arange(B, device=dev)
    # nearest neighbour; positions past K repeat node 0 and are never read
    free = torch.cat([torch.zeros(B, 1, dtype=torch.bool, device=dev), uncovered], 1)
    path = torch.zeros(B, M + 1, dtype=torch.long, device=dev)
    cur = torch.zeros(B, dtype=torch.long, device=dev)
    for p in range(1, M + 1):
        d = D[rows, cur].masked_fill(~free, _INF)
        nxt = d.argmin(-1)
        ok = free[rows, nxt]
        nxt = torch.where(ok, nxt, torch.zeros_like(nxt))
        path[:, p] = nxt
        free[rows, nxt] = False
        cur = torch.where(ok, nxt, cur)
    # 2-opt: reversing positions i..j (1 <= i < j <= K) replaces the edges (i-1, i) and
    # (j, j+1) by (i-1, j) and (i, j+1); the path is open, so at j = K only one edge changes
    pos = torch.arange(M + 1, device=dev)
    i_, j_ = pos.view(-1, 1), pos.view(1, -1)
    im1, jp1 = (pos - 1).clamp_min(0), (pos + 1).clamp_max(M)
    valid = (i_ >= 1) & (i_ < j_) & (j_ <= K.view(B, 1, 1))
    at_end = j_ == K.view(B, 1, 1)
    tol = 1e-6 * (1.0 + D.amax((-1, -2)))
    act = rows[K >= 2]  # the envs whose path may still shorten
    for _ in range(2 * M if max_rounds is None else max_rounds):
        if act.numel() == 0:
            break
        n = act.numel()
        pa = path[act]
        idx = pa.unsqueeze(-1).expand(n, M + 1, M + 1)
        Dp = D[act].gather(1, idx).gather(2, idx.transpose(1, 2))  # D between path positions
        leg = Dp.gather(2, jp1.expand(n, 1, -1).transpose(1, 2)).squeeze(-1)  # (p, p+1)
        # delta[i, j] = D(i-1, j) - D(i-1, i) + [j < K] (D(i, j+1) - D(j, j+1))
        delta = (Dp.index_select(1, im1) - leg.index_select(1, im1).unsqueeze(-1)
                 + torch.where(at_end[act], 0.0, Dp.index_select(2, jp1) - leg.unsqueeze(1)))
        delta = delta.masked_fill(~valid[act], _INF).view(n, -1)
        gain, best = delta.min(-1)
        improve = gain < -tol[act]
        act, pa, best = act[improve], pa[improve], best[improve]
        bi, bj = (best // (M + 1)).view(-1, 1), (best % (M + 1)).view(-1, 1)
        inside = (pos >= bi) & (pos <= bj)
        path[act] = torch.gather(pa, 1, torch.where(inside, bi + bj - pos, pos))
    legs = D[rows.view(B, 1), path[:, :-1], path[:, 1:]]
    along = torch.cat([torch.zeros_like(legs[:, :1]), legs.cumsum(-1)], 1)  # [B, M+1]
    on_path = pos <= K.view(B, 1)
    out = torch.full_like(along, _INF)
    # positions past K write node 0 (dropped below), so every PoI gets its own position
    out.scatter_(1, torch.where(on_path, path, torch.zeros_like(path)),
                 torch.where(on_path, along, torch.zeros_like(along)))
    out = torch.where(uncovered, out[:, 1:], torch.full_like(poi[..., 0], _INF))
    return out
