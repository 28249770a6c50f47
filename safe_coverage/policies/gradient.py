"""The gradient-based coverage controller of eq. (28), the paper's model-based baseline.

$$
v^{cmd}_i = -k^{cov} \\frac{\\partial e}{\\partial x_i} - k^{col} \\sum_{j \\ne i}
\\frac{\\partial P_{ij}}{\\partial x_i},
\\qquad
P_{ij} = \\Big(\\min\\Big\\{0, \\frac{\\|x_i - x_j\\|^2 - R_s^2}
{\\|x_i - x_j\\|^2 - (2R_m)^2}\\Big\\}\\Big)^2 .
$$

With the sensing model (5), `-de/dx_i = sum_{j uncovered, d_ij <= R_s}
P(x_i, p_j) * 2 (p_j - x_i) / R_s^2`: it pulls a UAV towards the uncovered PoIs it
senses. Eq. (28) is a single-integrator velocity law ([8] of the paper); on the double
integrator the command is saturated to `v_max` and tracked in one step,
`u = (v_cmd - v) / dt`, saturated to `u_max`. Where no uncovered PoI is within
sensing range the gradient vanishes, and the UAV flies at `v_max` towards its nearest
uncovered PoI (the usual escape of [8]); when every PoI is covered it stops. The
controller uses global information and ignores connectivity, as in the paper.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from ..envs.config import CoverageConfig
from ..envs.graph import squared_distance
from ..envs.model import clip_norm, sensing_quality, velocity_tracking_acceleration

__all__ = ["GradientCoveragePolicy"]


class GradientCoveragePolicy(TensorDictModuleBase):
    """Eq. (28) as a TensorDict policy on the env's true-state keys.

    Args:
        config: the env's `CoverageConfig`.

    Keyword Args:
        k_cov: coverage gain k^cov (paper: 1).
        k_col: collision-avoidance gain k^col (paper: 0.1).
        avoid_obstacles: also add the collision potential for obstacles (radius R_o);
            off in the paper.
        action_key: where the acceleration is written.

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(num_envs=4, seed=0)
        >>> policy = GradientCoveragePolicy(env.config)
        >>> policy(env.reset())["agents", "action"].shape
        torch.Size([4, 4, 2])
    """

    def __init__(
        self,
        config: CoverageConfig,
        *,
        k_cov: float = 1.0,
        k_col: float = 0.1,
        avoid_obstacles: bool = False,
        action_key: tuple[str, ...] = ("agents", "action"),
    ) -> None:
        super().__init__()
        if config.action_type != "continuous":
            raise ValueError("GradientCoveragePolicy needs CoverageConfig.action_type='continuous'")
        for name, v in (("k_cov", k_cov), ("k_col", k_col)):
            if not v >= 0:
                raise ValueError(f"{name}={v!r}: must be >= 0")
        self.config = config
        self.k_cov, self.k_col, self.avoid_obstacles = float(k_cov), float(k_col), avoid_obstacles
        self.action_key = action_key
        self.in_keys = [("agents", "position"), ("agents", "velocity"), "poi_position",
                        "poi_coverage", "obstacle_position"]
        self.out_keys = [action_key]

    def velocity_command(
        self, x: Tensor, poi: Tensor, coverage: Tensor, obstacles: Tensor | None = None
    ) -> Tensor:
        """The saturated velocity command `[B, N, 2]` of eq. (28)."""
        cfg = self.config
        Rs2, Rm2 = cfg.sensing_radius**2, (2 * cfg.uav_radius) ** 2
        uncovered = coverage < cfg.coverage_target  # [B,M]
        d2 = squared_distance(x, poi)  # [B,N,M]
        P = sensing_quality(x, poi, cfg.peak_sensing, cfg.sensing_radius, sqdist=d2)
        w = P * uncovered.unsqueeze(1) * (2.0 / Rs2)  # [B,N,M]
        grad_cov = torch.einsum("bnm,bmk->bnk", w, poi) - w.sum(-1, keepdim=True) * x  # = -de/dx
        v = self.k_cov * grad_cov
        v = v + self.k_col * self._repulsion(x, x, Rm2, exclude_self=True)
        if self.avoid_obstacles and obstacles is not None and obstacles.shape[1]:
            v = v + self.k_col * self._repulsion(x, obstacles, cfg.obstacle_safe_distance**2)
        # no uncovered PoI sensed: head for the nearest uncovered one at full speed
        sensed = (w > 0).any(-1, keepdim=True)
        far = torch.where(uncovered.unsqueeze(1), d2, torch.full_like(d2, float("inf")))
        nearest = far.argmin(-1)  # [B,N]
        target = torch.gather(poi, 1, nearest.unsqueeze(-1).expand(*nearest.shape, 2))
        heading = target - x
        heading = heading / heading.norm(dim=-1, keepdim=True).clamp_min(1e-9) * cfg.v_max
        any_left = uncovered.any(-1).view(-1, 1, 1)
        v = torch.where(sensed, v, torch.where(any_left, heading, torch.zeros_like(v)))
        return clip_norm(v, cfg.v_max)

    def _repulsion(self, x: Tensor, y: Tensor, r_min2: float, exclude_self: bool = False) -> Tensor:
        """`-sum_j dP_ij/dx_i` of the paper's potential (detection radius R_s), `[B, N, 2]`.

        `P = min(0, r)^2` with `r = (d^2 - R_s^2) / (d^2 - r_min^2)`, so for
        `r_min^2 < d^2 < R_s^2`: `dP/dx_i = 2 r (R_s^2 - r_min^2) / (d^2 - r_min^2)^2
        * 2 (x_i - x_j)`, and zero beyond R_s. The potential is singular at
        `d = r_min`; the denominator is floored at `1e-6` so the push stays finite
        (the velocity saturation bounds it anyway).
        """
        Rs2 = self.config.sensing_radius**2
        diff = x.unsqueeze(2) - y.unsqueeze(1)  # [B,N,J,2]
        d2 = diff.square().sum(-1)
        den = (d2 - r_min2).clamp_min(1e-6)
        r = (d2 - Rs2) / den
        active = d2 < Rs2
        if exclude_self:
            active = active & ~torch.eye(x.shape[1], dtype=torch.bool, device=x.device)
        coef = torch.where(active, 2.0 * r * (Rs2 - r_min2) / den.square() * 2.0, 0.0)
        return -(coef.unsqueeze(-1) * diff).sum(2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        x = tensordict.get(("agents", "position"))
        v = tensordict.get(("agents", "velocity"))
        obst = tensordict.get("obstacle_position", None)
        v_cmd = self.velocity_command(x, tensordict.get("poi_position"),
                                      tensordict.get("poi_coverage"), obst)
        cfg = self.config
        u = velocity_tracking_acceleration(v_cmd, v, cfg.dt, cfg.v_max, cfg.u_max)
        tensordict.set(self.action_key, u)
        return tensordict
