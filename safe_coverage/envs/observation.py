"""The per-agent observation s_i (Section IV-A): layout, builder and splitter.

Layout of `("agents", "observation")[..., i, :]` (K obstacles, M PoIs, N UAVs):

==========================  =========  ===============================================
part                        dims       content
==========================  =========  ===============================================
`own_position`            2          x_i
`own_velocity`            2          v_i
`obstacle_position`       2K         p_l^ob if `||x_i - p_l|| <= R_s` else 0
`other_position`          2(N-1)     x_j, j != i in index order, if j is in i's
                                       connected component, else 0
`other_velocity`          2(N-1)     v_j, same rule
`poi`                     3M         (p_m, C* - Gamma_N(p_m)) clipped at 0, per PoI
`other_known`             N-1        1 where x_j, v_j are known (same component)
`obstacle_visible`        K          1 where obstacle l is within sensing range
`agent_id`                N or 0     one-hot i, only with `observe_agent_id`
==========================  =========  ===============================================

With `observation_frame="relative"` obstacle, other-UAV and PoI positions are offsets
from the observing UAV (`p - x_i`); its own position stays absolute. With
`poi_order="nearest"` every UAV sees the PoIs sorted for itself: uncovered ones first,
nearest first within each group (a permutation-invariant encoding an MLP can use; the
slot no longer names a fixed PoI).

The first `4N + 3M + 2K` dims are the paper's input layer (Section V-C); the next
`N - 1 + K` are masks that tell a zero from an unknown. `observe_agent_id` (not in
the paper) appends the observer's one-hot index, so that actors with shared parameters
can take different roles. With
`normalize_observations` positions are divided by `area_size`, velocities by
`v_max` and remaining coverage by `C*`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .config import CoverageConfig

__all__ = ["ObservationLayout"]


@dataclass(frozen=True)
class ObservationLayout:
    """Offsets of every part of the observation vector for one config."""

    n_agents: int
    n_pois: int
    n_obstacles: int
    agent_id: bool = False

    @classmethod
    def from_config(cls, config: CoverageConfig) -> ObservationLayout:
        return cls(config.n_agents, config.n_pois, config.n_obstacles, config.observe_agent_id)

    @classmethod
    def from_dim(cls, dim: int, n_agents: int, n_obstacles: int,
                 agent_id: bool = False) -> ObservationLayout:
        """The layout whose vector has `dim` entries, given N, K and the id flag.

        The PoI count is the one unknown: $M = (dim - 5N - 3K + 1 - N_{id}) / 3$ with
        $N_{id} = N$ for `agent_id` else 0 (every other part's size is fixed by N and K).

        Raises:
            ValueError: `dim` leaves no whole, positive number of PoIs.

        Examples:
            >>> ObservationLayout.from_dim(88, n_agents=4, n_obstacles=0).n_pois
            23
        """
        rest = dim - (5 * n_agents - 1 + 3 * n_obstacles + (n_agents if agent_id else 0))
        if rest < 3 or rest % 3:
            raise ValueError(
                f"an observation of {dim} dims does not fit N={n_agents} UAVs, K={n_obstacles} "
                f"obstacles{' and an agent id' if agent_id else ''}: it needs 5N - 1 + 3K"
                f"{' + N' if agent_id else ''} + 3M dims for some M >= 1")
        return cls(n_agents, rest // 3, n_obstacles, agent_id)

    @property
    def sizes(self) -> dict[str, int]:
        n, m, k = self.n_agents, self.n_pois, self.n_obstacles
        return {
            "own_position": 2,
            "own_velocity": 2,
            "obstacle_position": 2 * k,
            "other_position": 2 * (n - 1),
            "other_velocity": 2 * (n - 1),
            "poi": 3 * m,
            "other_known": n - 1,
            "obstacle_visible": k,
            "agent_id": n if self.agent_id else 0,
        }

    @property
    def slices(self) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in self.sizes.items():
            out[name] = slice(start, start + size)
            start += size
        return out

    @property
    def dim(self) -> int:
        return sum(self.sizes.values())

    @property
    def core_dim(self) -> int:
        """4N + 3M + 2K."""
        return 4 * self.n_agents + 3 * self.n_pois + 2 * self.n_obstacles

    def split(self, obs: Tensor) -> dict[str, Tensor]:
        """Split `obs [..., dim]` into named, shaped parts (views, no copy).

        Returns `own_position [...,2]`, `own_velocity [...,2]`,
        `obstacle_position [...,K,2]`, `other_position [...,N-1,2]`,
        `other_velocity [...,N-1,2]`, `poi_position [...,M,2]`,
        `poi_remaining [...,M]`, `other_known [...,N-1]`, `obstacle_visible [...,K]`,
        `agent_id [...,N or 0]`.

        Examples:
            >>> layout = ObservationLayout(n_agents=4, n_pois=20, n_obstacles=0)
            >>> parts = layout.split(torch.zeros(8, 4, layout.dim))
            >>> parts["poi_position"].shape
            torch.Size([8, 4, 20, 2])
        """
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observation has {obs.shape[-1]} dims, layout expects {self.dim}")
        s = self.slices
        lead = obs.shape[:-1]
        poi = obs[..., s["poi"]].reshape(*lead, self.n_pois, 3)
        return {
            "own_position": obs[..., s["own_position"]],
            "own_velocity": obs[..., s["own_velocity"]],
            "obstacle_position": obs[..., s["obstacle_position"]].reshape(*lead, self.n_obstacles, 2),
            "other_position": obs[..., s["other_position"]].reshape(*lead, self.n_agents - 1, 2),
            "other_velocity": obs[..., s["other_velocity"]].reshape(*lead, self.n_agents - 1, 2),
            "poi_position": poi[..., :2],
            "poi_remaining": poi[..., 2],
            "other_known": obs[..., s["other_known"]],
            "obstacle_visible": obs[..., s["obstacle_visible"]],
            "agent_id": obs[..., s["agent_id"]],
        }


def others_index(n: int, device: torch.device | str = "cpu") -> Tensor:
    """`[n, n-1]` index of the other agents j != i, in index order."""
    idx = torch.arange(n, device=device).expand(n, n)
    keep = ~torch.eye(n, dtype=torch.bool, device=device)
    return idx[keep].view(n, n - 1)


def build_observation(
    config: CoverageConfig,
    others: Tensor,
    position: Tensor,
    velocity: Tensor,
    obstacles: Tensor,
    poi_position: Tensor,
    poi_coverage: Tensor,
    reach: Tensor,
    obstacle_sqdist: Tensor,
) -> Tensor:
    """Observation `[B, N, dim]` from the true state (see the module docstring).

    Args:
        others: `[N, N-1]` from `others_index`.
        reach: `[B, N, N]` bool, j in i's connected component (communication graph).
        obstacle_sqdist: `[B, N, K]` squared UAV-obstacle distances.
    """
    B, N, _ = position.shape
    M, K = poi_position.shape[1], obstacles.shape[1]
    if config.normalize_observations:
        ps, vs, cs = 1.0 / config.area_size, 1.0 / config.v_max, 1.0 / config.coverage_target
    else:
        ps = vs = cs = 1.0
    # write every part into one preallocated buffer (cat of expanded parts is ~3x slower)
    n_id = N if config.observe_agent_id else 0
    obs = position.new_empty(B, N, 4 * N + 3 * M + 3 * K + N - 1 + n_id)
    c = 0

    def put(part: Tensor, width: int) -> None:
        nonlocal c
        obs[..., c : c + width] = part
        c += width

    put(position * ps, 2)
    put(velocity * vs, 2)
    # origin of every other position: 0 (absolute frame) or the observing UAV (relative)
    origin = position.unsqueeze(2) if config.observation_frame == "relative" else 0.0  # [B,N,1,2]
    if K:
        visible = obstacle_sqdist <= config.sensing_radius**2  # [B,N,K]
        ob = torch.where(visible.unsqueeze(-1), (obstacles.unsqueeze(1) - origin) * ps, 0.0)
        put(ob.reshape(B, N, 2 * K), 2 * K)
    known = torch.gather(reach, 2, others.expand(B, N, N - 1))  # [B,N,N-1]
    # one gather for positions and velocities of the others: [B, N, N-1, (x, v), 2]
    pv = torch.stack([position, velocity * (vs / ps)], -2)[:, others]  # [B,N,N-1,2,2]
    if config.observation_frame == "relative":
        pv[..., 0, :] -= position.unsqueeze(2)
    pv = pv.mul_(ps).masked_fill_(~known.view(B, N, N - 1, 1, 1), 0.0)
    put(pv.transpose(2, 3).reshape(B, N, 4 * (N - 1)), 4 * (N - 1))
    remaining = (config.coverage_target - poi_coverage).clamp_min(0.0) * cs
    if config.observation_frame == "relative" or config.poi_order == "nearest":
        rel = ((poi_position.unsqueeze(1) - origin) * ps).expand(B, N, M, 2)
        rem = remaining.unsqueeze(1).unsqueeze(-1).expand(B, N, M, 1)
        poi = torch.cat([rel, rem], -1)  # [B,N,M,3]
        if config.poi_order == "nearest":
            # per observer: uncovered PoIs first, each group nearest first
            d2 = (poi_position.unsqueeze(1) - position.unsqueeze(2)).square().sum(-1)
            key = d2 + (remaining <= 0).unsqueeze(1) * (4.0 * config.area_size**2 + 1.0)
            order = key.argsort(-1).unsqueeze(-1).expand(B, N, M, 3)
            poi = torch.gather(poi, 2, order)
        put(poi.reshape(B, N, 3 * M), 3 * M)
    else:
        poi = torch.cat([poi_position * ps, remaining.unsqueeze(-1)], -1).reshape(B, 1, 3 * M)
        put(poi, 3 * M)
    put(known, N - 1)
    if K:
        put(visible, K)
    if n_id:
        put(torch.eye(N, dtype=obs.dtype, device=obs.device), N)
    return obs
