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

**The local observation** (`observation="local"`, `LocalObservationLayout`): a size
independent of N, M and K, with `k_a = local_neighbours`, `k_p = local_pois`,
`k_o = local_obstacles` slots:

==========================  =========  ===============================================
part                        dims       content
==========================  =========  ===============================================
`own_position`            2          x_i
`own_velocity`            2          v_i
`neighbour_position`      2 k_a      x_j - x_i of the k_a nearest UAVs within R_c
`neighbour_velocity`      2 k_a      v_j, same UAVs
`poi`                     3 k_p      (p_m - x_i, C* - Gamma_N(p_m)) of the k_p nearest
                                       uncovered PoIs
`obstacle_position`       2 k_o      p_l - x_i of the k_o nearest obstacles within R_s
`neighbour_mask`          k_a        1 on a filled UAV slot
`poi_mask`                k_p        1 on a filled PoI slot
`obstacle_mask`           k_o        1 on a filled obstacle slot
==========================  =========  ===============================================

Slots are nearest first; an empty slot (fewer UAVs in range, fewer uncovered PoIs, ...)
is zero with mask 0. The env also returns the masks as the bool key
`("agents", "observation_mask") [B, N, k_a + k_p + k_o]` and the neighbours' indices as
`("agents", "neighbour_index") [B, N, k_a]` (-1 on an empty slot). With
`normalize_observations` the own position is divided by `area_size`, UAV offsets by R_c,
obstacle offsets by R_s, PoI offsets by `area_size`, velocities by `v_max` and remaining
coverage by `C*`. Cost per step up to 64 UAVs: one `topk` over the `[B, N, N]` squared
distances the env computes anyway, one over `[B, N, M]` and one over `[B, N, K]`; above,
the env picks the slots from its radius search and a k-d tree (`safe_coverage.envs.sparse`)
and calls `assemble_local_observation`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from .config import ConfigError, CoverageConfig
from .graph import squared_distance

__all__ = ["ObservationLayout", "LocalObservationLayout", "observation_layout"]


@dataclass(frozen=True)
class ObservationLayout:
    """Offsets of every part of the observation vector for one config."""

    n_agents: int
    n_pois: int
    n_obstacles: int
    agent_id: bool = False

    @classmethod
    def from_config(cls, config: CoverageConfig) -> ObservationLayout:
        """The paper's layout for `config` (`observation="full"`; a `local` config's is
        `LocalObservationLayout`, `observation_layout` picks either).

        Raises:
            ConfigError: `config.observation` is `"local"`.
        """
        if config.observation != "full":
            raise ConfigError(
                f"ObservationLayout.from_config: CoverageConfig.observation={config.observation!r}; "
                "this layout is the 'full' observation's (use LocalObservationLayout or "
                "observation_layout(config))")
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


@dataclass(frozen=True)
class LocalObservationLayout:
    """Offsets of every part of the `local` observation (module docstring): `k_a` UAV,
    `k_p` PoI and `k_o` obstacle slots.

    Examples:
        >>> layout = LocalObservationLayout(neighbours=8, pois=8, obstacles=4)
        >>> layout.dim, layout.mask_dim
        (88, 20)
        >>> layout.split(torch.zeros(2, 1024, layout.dim))["neighbour_position"].shape
        torch.Size([2, 1024, 8, 2])
    """

    neighbours: int
    pois: int
    obstacles: int

    @classmethod
    def from_config(cls, config: CoverageConfig) -> LocalObservationLayout:
        return cls(config.local_neighbours, config.local_pois, config.local_obstacles)

    @property
    def sizes(self) -> dict[str, int]:
        a, p, o = self.neighbours, self.pois, self.obstacles
        return {
            "own_position": 2, "own_velocity": 2,
            "neighbour_position": 2 * a, "neighbour_velocity": 2 * a,
            "poi": 3 * p, "obstacle_position": 2 * o,
            "neighbour_mask": a, "poi_mask": p, "obstacle_mask": o,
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
    def mask_dim(self) -> int:
        """Length of `("agents", "observation_mask")`: `k_a + k_p + k_o`."""
        return self.neighbours + self.pois + self.obstacles

    def split(self, obs: Tensor) -> dict[str, Tensor]:
        """Split `obs [..., dim]` into named, shaped parts (views): `own_position [...,2]`,
        `own_velocity [...,2]`, `neighbour_position`/`neighbour_velocity [...,k_a,2]`,
        `poi_position [...,k_p,2]`, `poi_remaining [...,k_p]`,
        `obstacle_position [...,k_o,2]` and the masks `neighbour_mask [...,k_a]`,
        `poi_mask [...,k_p]`, `obstacle_mask [...,k_o]`."""
        if obs.shape[-1] != self.dim:
            raise ValueError(f"observation has {obs.shape[-1]} dims, layout expects {self.dim}")
        s, lead = self.slices, obs.shape[:-1]
        poi = obs[..., s["poi"]].reshape(*lead, self.pois, 3)
        return {
            "own_position": obs[..., s["own_position"]],
            "own_velocity": obs[..., s["own_velocity"]],
            "neighbour_position": obs[..., s["neighbour_position"]].reshape(*lead, self.neighbours, 2),
            "neighbour_velocity": obs[..., s["neighbour_velocity"]].reshape(*lead, self.neighbours, 2),
            "poi_position": poi[..., :2],
            "poi_remaining": poi[..., 2],
            "obstacle_position": obs[..., s["obstacle_position"]].reshape(*lead, self.obstacles, 2),
            "neighbour_mask": obs[..., s["neighbour_mask"]],
            "poi_mask": obs[..., s["poi_mask"]],
            "obstacle_mask": obs[..., s["obstacle_mask"]],
        }


def observation_layout(config: CoverageConfig) -> ObservationLayout | LocalObservationLayout:
    """The layout of `config`'s observation: `ObservationLayout` (`full`) or
    `LocalObservationLayout` (`local`)."""
    if config.observation == "local":
        return LocalObservationLayout.from_config(config)
    return ObservationLayout.from_config(config)


def _nearest(sqdist: Tensor, k: int, within: float | None = None,
             exclude: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Indices `[..., k]` of the `k` smallest entries of `sqdist [..., n]` (nearest first)
    and a bool mask of the filled slots: entries beyond `within**2` or under `exclude`
    do not count; slots past `n` or past the entries that count are empty (index -1)."""
    lead, n = sqdist.shape[:-1], sqdist.shape[-1]
    kk = min(k, n)
    key = sqdist
    if within is not None:
        key = key.masked_fill(key > within * within, torch.inf)
    if exclude is not None:
        key = key.masked_fill(exclude, torch.inf)
    if kk:
        val, idx = key.topk(kk, dim=-1, largest=False, sorted=True)
        ok = torch.isfinite(val)
    else:
        idx = torch.zeros(*lead, 0, dtype=torch.int64, device=sqdist.device)
        ok = torch.zeros(*lead, 0, dtype=torch.bool, device=sqdist.device)
    if kk < k:
        pad = k - kk
        idx = torch.cat([idx, idx.new_zeros(*lead, pad)], -1)
        ok = torch.cat([ok, ok.new_zeros(*lead, pad)], -1)
    return idx.masked_fill(~ok, -1), ok


def _take(values: Tensor, idx: Tensor, ok: Tensor) -> Tensor:
    """`values [B, n, d]` at `idx [B, N, k]` (-1: empty, zero) -> `[B, N, k, d]`."""
    B, N, k = idx.shape
    if values.shape[1] == 0:
        return values.new_zeros(B, N, k, values.shape[-1])
    flat = idx.clamp_min(0).reshape(B, N * k, 1).expand(B, N * k, values.shape[-1])
    out = torch.gather(values, 1, flat).reshape(B, N, k, values.shape[-1])
    return out.masked_fill(~ok.unsqueeze(-1), 0.0)


def build_local_observation(
    config: CoverageConfig,
    position: Tensor,
    velocity: Tensor,
    obstacles: Tensor,
    poi_position: Tensor,
    poi_coverage: Tensor,
    sqdist: Tensor,
    obstacle_sqdist: Tensor,
    poi_sqdist: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """The `local` observation `[B, N, dim]`, its mask `[B, N, k_a + k_p + k_o]` (bool) and
    the neighbours' indices `[B, N, k_a]` (-1: empty), from the true state.

    Args:
        sqdist: `[B, N, N]` squared UAV-UAV distances.
        obstacle_sqdist: `[B, N, K]` squared UAV-obstacle distances.
        poi_sqdist: `[B, N, M]` squared UAV-PoI distances, if already computed.
    """
    cfg = config
    N = position.shape[1]
    layout = LocalObservationLayout.from_config(cfg)
    eye = torch.eye(N, dtype=torch.bool, device=position.device)
    a_idx, a_ok = _nearest(sqdist, layout.neighbours, cfg.comm_radius, eye)
    remaining = (cfg.coverage_target - poi_coverage).clamp_min(0.0)  # [B, M]
    d2_poi = squared_distance(position, poi_position) if poi_sqdist is None else poi_sqdist
    p_idx, p_ok = _nearest(d2_poi, layout.pois, None, (remaining <= 0).unsqueeze(1))
    o_idx, o_ok = _nearest(obstacle_sqdist, layout.obstacles, cfg.sensing_radius)
    return assemble_local_observation(cfg, position, velocity, obstacles, poi_position,
                                      poi_coverage, (a_idx, a_ok), (p_idx, p_ok), (o_idx, o_ok))


def assemble_local_observation(
    config: CoverageConfig,
    position: Tensor,
    velocity: Tensor,
    obstacles: Tensor,
    poi_position: Tensor,
    poi_coverage: Tensor,
    neighbours: tuple[Tensor, Tensor],
    pois: tuple[Tensor, Tensor],
    near_obstacles: tuple[Tensor, Tensor],
) -> tuple[Tensor, Tensor, Tensor]:
    """`build_local_observation` from the slots already chosen: `(index [B, N, k], ok)` of
    the UAVs, the uncovered PoIs and the obstacles, nearest first (-1: empty)."""
    cfg = config
    B, N, _ = position.shape
    (a_idx, a_ok), (p_idx, p_ok), (o_idx, o_ok) = neighbours, pois, near_obstacles
    if cfg.normalize_observations:
        ps, rs, os_, vs, cs = (1.0 / cfg.area_size, 1.0 / cfg.comm_radius, 1.0 / cfg.sensing_radius,
                               1.0 / cfg.v_max, 1.0 / cfg.coverage_target)
    else:
        ps = rs = os_ = vs = cs = 1.0
    remaining = (cfg.coverage_target - poi_coverage).clamp_min(0.0)  # [B, M]
    here = position.unsqueeze(2)  # [B, N, 1, 2]
    nbr = _take(torch.cat([position, velocity], -1), a_idx, a_ok)  # [B, N, k_a, 4]
    nbr_pos = (nbr[..., :2] - here).masked_fill_(~a_ok.unsqueeze(-1), 0.0) * rs
    nbr_vel = nbr[..., 2:] * vs
    poi = _take(torch.cat([poi_position, remaining.unsqueeze(-1)], -1), p_idx, p_ok)
    poi_rel = (poi[..., :2] - here).masked_fill_(~p_ok.unsqueeze(-1), 0.0) * ps
    ob = _take(obstacles, o_idx, o_ok)
    ob_rel = (ob - here).masked_fill_(~o_ok.unsqueeze(-1), 0.0) * os_
    mask = torch.cat([a_ok, p_ok, o_ok], -1)
    obs = torch.cat([
        position * ps, velocity * vs,
        nbr_pos.reshape(B, N, -1), nbr_vel.reshape(B, N, -1),
        torch.cat([poi_rel, poi[..., 2:] * cs], -1).reshape(B, N, -1),
        ob_rel.reshape(B, N, -1),
        mask.to(position.dtype),
    ], -1)
    return obs, mask, a_idx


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
