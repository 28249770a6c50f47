"""What one UAV knows, and its observation built from that alone.

`local_observation` builds agent `i`'s observation vector with the env's own
builder (`safe_coverage.envs.observation.build_observation`), so the layout, the
frame (absolute / relative), the PoI order and the normalisation are the env's by
construction. `local_information` is the simulation stand-in for motion capture
and the radio: from the true team state it extracts exactly what UAV `i` may use.

What a UAV knows (the env's observation rule, `docs/deployment.md`):

- its own position and velocity;
- position and velocity of every UAV in its *connected component* of the
  communication graph (`||x_i - x_j|| <= R_c`, relayed over several hops), in the
  observation's slots `j != i` in index order; the others are unknown;
- the obstacles within `R_s` of its position (the others are unknown);
- every PoI's position and remaining coverage `C* - Gamma_N(p_m)` (shared over the
  radio, as the paper's state s_i).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..envs.config import CoverageConfig
from ..envs.graph import adjacency, reachability, squared_distance
from ..envs.observation import build_observation, others_index

__all__ = ["LocalInformation", "local_information", "local_observation", "other_agents"]


def other_agents(n_agents: int, agent: int) -> list[int]:
    """The agent indices of the observation's neighbour slots: `j != agent` in index order.

    Examples:
        >>> other_agents(4, 2)
        [0, 1, 3]
    """
    return [j for j in range(n_agents) if j != agent]


@dataclass
class LocalInformation:
    """What UAV `agent` knows at one step (unbatched; see the module docstring).

    Attributes:
        own_position: `[2]` x_i [m].
        own_velocity: `[2]` v_i [m/s].
        neighbour_positions: `[N-1, 2]` x_j for the slots `j != i` (index order);
            rows of unknown UAVs are NaN.
        neighbour_velocities: `[N-1, 2]` v_j, NaN where unknown.
        obstacles: `[K, 2]` obstacle centres, NaN where not sensed.
        poi_positions: `[M, 2]` p_m [m].
        poi_remaining: `[M]` C* - Gamma_N(p_m) (not clipped).
    """

    own_position: Tensor
    own_velocity: Tensor
    neighbour_positions: Tensor
    neighbour_velocities: Tensor
    obstacles: Tensor
    poi_positions: Tensor
    poi_remaining: Tensor

    def as_kwargs(self) -> dict[str, Tensor]:
        """The keyword arguments of `UAVController.step`."""
        return dict(self.__dict__)


def local_information(
    config: CoverageConfig,
    agent: int,
    position: Tensor,
    velocity: Tensor,
    obstacles: Tensor,
    poi_position: Tensor,
    poi_coverage: Tensor,
) -> LocalInformation:
    """Extract UAV `agent`'s local information from the true (unbatched) team state.

    Uses the env's graph functions (disc graph of radius `R_c` on the true positions,
    connected components) and sensing rule (`||x_i - p_l|| <= R_s`).

    Args:
        config: the env config.
        agent: the UAV index.
        position: `[N, 2]` true positions.
        velocity: `[N, 2]` true velocities.
        obstacles: `[K, 2]` obstacle centres.
        poi_position: `[M, 2]`.
        poi_coverage: `[M]` Gamma_N(p_m).

    Examples:
        >>> from safe_coverage.envs import CoverageEnv
        >>> env = CoverageEnv(scenario="lab", seed=0)
        >>> td = env.reset()[0]
        >>> info = local_information(env.config, 1, td["agents", "position"],
        ...     td["agents", "velocity"], td["obstacle_position"], td["poi_position"],
        ...     td["poi_coverage"])
        >>> info.neighbour_positions.shape, info.poi_remaining.shape
        (torch.Size([3, 2]), torch.Size([10]))
    """
    n = config.n_agents
    if position.shape != (n, 2) or velocity.shape != (n, 2):
        raise ValueError(
            f"local_information: position and velocity must be [n_agents={n}, 2], got "
            f"{tuple(position.shape)} and {tuple(velocity.shape)}"
        )
    adj = adjacency(position, config.comm_radius, config.laplacian_weights)
    known = reachability(adj)[agent]  # [N] bool, i's connected component
    others = other_agents(n, agent)
    nan = torch.full((len(others), 2), float("nan"), dtype=position.dtype, device=position.device)
    mask = known[others].unsqueeze(-1)
    if obstacles.shape[0]:
        seen = (
            squared_distance(position[agent : agent + 1], obstacles)[0] <= config.sensing_radius**2
        )
        obst = torch.where(seen.unsqueeze(-1), obstacles, torch.full_like(obstacles, float("nan")))
    else:
        obst = obstacles.clone()
    return LocalInformation(
        own_position=position[agent].clone(),
        own_velocity=velocity[agent].clone(),
        neighbour_positions=torch.where(mask, position[others], nan),
        neighbour_velocities=torch.where(mask, velocity[others], nan),
        obstacles=obst,
        poi_positions=poi_position.clone(),
        poi_remaining=config.coverage_target - poi_coverage,
    )


def local_observation(
    config: CoverageConfig,
    agent: int,
    own_position: Tensor,
    own_velocity: Tensor,
    neighbour_positions: Tensor,
    neighbour_velocities: Tensor,
    neighbour_known: Tensor,
    obstacles: Tensor,
    poi_positions: Tensor,
    poi_remaining: Tensor,
) -> Tensor:
    """UAV `agent`'s observation `[obs_dim]`, built by the env's observation builder.

    The inputs are already validated (see `UAVController.step`): neighbour rows
    in slot order with `neighbour_known [N-1]` bool, `obstacles [K, 2]` with NaN for
    unknown ones (an obstacle farther than `R_s` from `own_position` is left out of
    the observation, as in the env). The team tensors handed to the builder hold the
    UAV at its own slot and the known neighbours at theirs; unknown slots are zeros and
    masked out by the builder.

    Examples:
        >>> from safe_coverage.envs import make_config
        >>> cfg = make_config("lab")
        >>> o = local_observation(cfg, 0, torch.zeros(2), torch.zeros(2),
        ...     torch.zeros(3, 2), torch.zeros(3, 2), torch.ones(3, dtype=torch.bool),
        ...     torch.zeros(0, 2), torch.rand(10, 2), torch.full((10,), 4.0))
        >>> o.shape
        torch.Size([49])
    """
    n = config.n_agents
    dtype, dev = own_position.dtype, own_position.device
    others = other_agents(n, agent)
    pos = torch.zeros(1, n, 2, dtype=dtype, device=dev)
    vel = torch.zeros(1, n, 2, dtype=dtype, device=dev)
    known = neighbour_known.unsqueeze(-1)
    pos[0, others] = torch.where(known, neighbour_positions, torch.zeros_like(neighbour_positions))
    vel[0, others] = torch.where(
        known, neighbour_velocities, torch.zeros_like(neighbour_velocities)
    )
    pos[0, agent] = own_position
    vel[0, agent] = own_velocity
    reach = torch.eye(n, dtype=torch.bool, device=dev).unsqueeze(0).clone()
    reach[0, agent, others] = neighbour_known
    seen = torch.isfinite(obstacles).all(-1)  # [K]
    obst = torch.where(seen.unsqueeze(-1), obstacles, torch.zeros_like(obstacles)).unsqueeze(0)
    d2 = squared_distance(pos, obst)  # [1, N, K]
    d2 = torch.where(seen.view(1, 1, -1), d2, torch.full_like(d2, float("inf")))
    coverage = (config.coverage_target - poi_remaining).unsqueeze(0)
    obs = build_observation(
        config,
        others_index(n, dev),
        pos,
        vel,
        obst,
        poi_positions.unsqueeze(0),
        coverage,
        reach,
        d2,
    )
    return obs[0, agent]
