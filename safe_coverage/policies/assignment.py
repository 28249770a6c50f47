r"""Assignment controllers: every UAV flies at full speed to the uncovered PoI it is assigned.

Both controllers re-plan every step from the true state. UAV `i` is charged, for PoI
`j`, the cost

$$
c_{ij} = \|x_i - p_j\| + w_{coh}\, \|p_j - \bar x\|, \qquad \bar x = \frac{1}{N}\sum_i x_i ,
$$

the distance to fly plus a cohesion term that prefers PoIs near the team's centroid
(a team that spreads out is held back by the connectivity barrier of a shield, so
PoIs the team can reach together are worth more). Only uncovered PoIs
(`Gamma_N(p_j) < C*`) take part.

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

__all__ = [
    "MOTION_SCALE",
    "MOTION_TERMS",
    "AssignmentPolicy",
    "GreedyAssignmentPolicy",
    "HungarianAssignmentPolicy",
    "greedy_assignment",
    "hungarian_assignment",
]

_INF = float("inf")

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
        centroid_pull: the weight of the motion term `centroid_pull` (finite).
        consensus: the weight of the motion term `consensus` (finite).
        action_key: where the acceleration is written.
    """

    def __init__(
        self,
        config: CoverageConfig,
        *,
        cohesion: float = 10.0,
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
        cohesion = float(cohesion)
        if not (cohesion >= 0 and cohesion < _INF):
            raise ValueError(f"cohesion={cohesion!r}: must be a finite number >= 0")
        motion = {"centroid_pull": centroid_pull, "consensus": consensus}
        for name, w in motion.items():
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not np.isfinite(w):
                raise ValueError(f"{name}={w!r}: must be a finite number")
        self.config = config
        self.cohesion = cohesion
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
        uncovered = (coverage < self.config.coverage_target).unsqueeze(1)
        return torch.where(uncovered, c, torch.full_like(c, _INF))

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
        d = torch.where(torch.isinf(cost), torch.full_like(cost, _INF), dist)
        nearest = d.argmin(-1)
        has_any = torch.isfinite(d).any(-1)
        idx = torch.where(idx >= 0, idx, nearest)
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

    `N` rounds of one `argmin` over `[B, N * M]`; no Python loop over envs.

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> GreedyAssignmentPolicy(env.config)(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def assign(self, cost: Tensor) -> Tensor:
        return greedy_assignment(cost)


class HungarianAssignmentPolicy(AssignmentPolicy):
    """The optimal assignment of UAVs to uncovered PoIs (Kuhn-Munkres), per env.

    Uses `scipy.optimize.linear_sum_assignment` on each env's `N x M_uncovered` cost
    (a Python loop over envs, on the CPU).

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> HungarianAssignmentPolicy(env.config)(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def assign(self, cost: Tensor) -> Tensor:
        return hungarian_assignment(cost)


def greedy_assignment(cost: Tensor) -> Tensor:
    """Sequential greedy matching of a cost `[B, N, M]` (`inf`: not allowed): the
    cheapest (UAV, PoI) pair first, both removed, `N` rounds; PoI index `[B, N]`
    (`-1`: none left)."""
    B, N, M = cost.shape
    c = cost.clone()
    idx = torch.full((B, N), -1, dtype=torch.long, device=cost.device)
    rows = torch.arange(B, device=cost.device)
    for _ in range(N):
        flat = c.reshape(B, N * M)
        best = flat.argmin(-1)
        ok = torch.isfinite(flat[rows, best])
        i, j = best // M, best % M
        idx[rows[ok], i[ok]] = j[ok]
        c[rows[ok], i[ok], :] = _INF  # the UAV is taken
        c[rows[ok], :, j[ok]] = _INF  # the PoI is claimed
    return idx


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
