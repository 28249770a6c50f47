r"""Permutation-invariant actor networks over the observation's item sets (DeepSets).

`DeepSetsActor` (`TrainConfig.actor_encoder="deepsets"`) replaces the actor's
`MultiAgentMLP` with the same interface (`[..., N, obs_dim] -> [..., N, 2]`, one set
of parameters for every agent) but reads each agent's observation as three *sets* of
items, after Zaheer et al., "Deep Sets" (2017):

| set | item features | valid where |
|---|---|---|
| PoIs | $(\Delta p_m, r_m, \lVert\Delta p_m\rVert)$: offset, remaining coverage $C^* - \Gamma_N(p_m)$ | $r_m > 0$ (uncovered) |
| other UAVs | $(\Delta x_j, v_j, \lVert\Delta x_j\rVert)$ | `other_known` |
| obstacles | $(\Delta p_l, \lVert\Delta p_l\rVert)$ | `obstacle_visible` |

Each set $S$ is encoded item by item by its own small MLP $\phi_S$ and pooled over its
valid items by a masked mean and a masked max,

$$
g_S = \Big[\tfrac{1}{|V_S|}\sum_{k \in V_S} \phi_S(s_k),\;
\max_{k \in V_S} \phi_S(s_k),\; \mathbb{1}[V_S \neq \emptyset]\Big],
$$

(both zero for an empty $V_S$, which the flag tells apart), and an MLP $\rho$ maps the
agent's own features to the output,

$$
\pi(o_i) = \rho\big(x_i, v_i, g_{PoI}, g_{UAV}, g_{obst}[, e_i]\big),
$$

with $e_i$ the one-hot agent id when the env observes it (`observe_agent_id`). Covered
PoIs are masked out: the task's reward and termination depend on uncovered PoIs only,
and masking makes the pooled features independent of how many PoIs are already done.
An invalid item cannot change the output (it enters neither the mean nor the max), and
the output does not depend on the order of the items within a set.

No weight depends on M, K or (without the agent id) N: the network holds the obstacle
count K and the id flag of the env it serves, reads N from the agent dimension and M
from the observation size at every call (`ObservationLayout.from_dim`). A policy
trained with M = 20 PoIs runs on an env with any M; `fit_policy_to_env` points it at
an env with another K (and checks that an MLP actor's observation size fits). The
offsets must be relative to the observing UAV: the encoder needs
`observation_frame="relative"` (`validate_actor_encoder`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn
from torchrl.modules import MLP, MultiAgentMLP

from ..envs.config import CoverageConfig, make_config
from ..envs.observation import ObservationLayout

__all__ = ["ACTOR_ENCODERS", "DeepSetsActor", "fit_policy_to_env", "masked_pool",
           "validate_actor_encoder"]

ACTOR_ENCODERS = ("mlp", "deepsets")
"""Accepted values of `TrainConfig.actor_encoder`."""

_POI_FEATURES, _UAV_FEATURES, _OBSTACLE_FEATURES = 4, 5, 3


def masked_pool(h: Tensor, valid: Tensor) -> Tensor:
    """Masked mean, masked max and a non-empty flag over the item dim of encodings `h >= 0`.

    Invalid items are zeroed; since every encoding is non-negative (each $\\phi$ ends with
    a ReLU), the max over the zeroed items is the max over the valid ones, and 0 for a set
    without valid items.

    Args:
        h: `[..., n_items, E]` non-negative item encodings.
        valid: `[..., n_items]` bool.

    Returns:
        `[..., 2E + 1]`: mean and max over the valid items (zeros where none is
        valid), then 1 where at least one item is valid, else 0.
    """
    lead, e = h.shape[:-2], h.shape[-1]
    if h.shape[-2] == 0:
        return h.new_zeros(*lead, 2 * e + 1)
    w = valid.to(h.dtype).unsqueeze(-1)
    count = w.sum(-2)  # [..., 1]
    hw = h * w
    return torch.cat([hw.sum(-2) / count.clamp_min(1), hw.amax(-2), (count > 0).to(h.dtype)], -1)


def _with_distance(offset: Tensor, *extra: Tensor) -> Tensor:
    return torch.cat([offset, *extra, offset.norm(dim=-1, keepdim=True)], -1)


class DeepSetsActor(nn.Module):
    """A permutation-invariant decentralised actor `[..., N, obs_dim] -> [..., N, out]`.

    See the module docstring for the architecture. Parameters are shared by every agent.

    Args:
        n_agents: N of the env it is built for (the agent-id width, when observed).
        n_obstacles: K of the env whose observations it splits (`set_obstacles` changes it).
        agent_id: the observation ends with the one-hot agent id.
        out_features: outputs per agent (2: a velocity command or an acceleration).
        num_cells: width of $\\rho$'s hidden layers.
        depth: hidden layers of $\\rho$.
        item_cells: width of every $\\phi$ (one hidden layer and a ReLU output of this width).
        activation_class: the activation of every layer.
        device: where the parameters live.

    Examples:
        >>> net = DeepSetsActor(n_agents=4, n_obstacles=0)
        >>> for m in (10, 40):
        ...     dim = ObservationLayout(4, m, 0).dim
        ...     print(net(torch.zeros(8, 4, dim)).shape)
        torch.Size([8, 4, 2])
        torch.Size([8, 4, 2])
    """

    def __init__(self, n_agents: int, n_obstacles: int, agent_id: bool = False, *,
                 out_features: int = 2, num_cells: int = 256, depth: int = 2,
                 item_cells: int = 32, activation_class: type[nn.Module] = nn.ReLU,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        self.n_agents, self.agent_id = int(n_agents), bool(agent_id)
        self.set_obstacles(n_obstacles)

        def phi(n_in: int) -> nn.Sequential:
            return nn.Sequential(
                MLP(in_features=n_in, out_features=item_cells, depth=1, num_cells=item_cells,
                    activation_class=activation_class, device=device),
                nn.ReLU())  # encodings >= 0, as masked_pool needs

        self.phi_poi = phi(_POI_FEATURES)
        self.phi_uav = phi(_UAV_FEATURES)
        self.phi_obstacle = phi(_OBSTACLE_FEATURES)
        n_in = 4 + 3 * (2 * item_cells + 1) + (self.n_agents if self.agent_id else 0)
        self.rho = MLP(in_features=n_in, out_features=out_features, depth=depth,
                       num_cells=num_cells, activation_class=activation_class, device=device)

    def set_obstacles(self, n_obstacles: int) -> None:
        """Split observations of an env with `n_obstacles` obstacles from now on."""
        if isinstance(n_obstacles, bool) or not isinstance(n_obstacles, int) or n_obstacles < 0:
            raise ValueError(f"DeepSetsActor: n_obstacles={n_obstacles!r} must be an int >= 0")
        self.n_obstacles = n_obstacles

    def layout(self, obs_dim: int, n_agents: int) -> ObservationLayout:
        """The layout of an observation of `obs_dim` dims for `n_agents` agents.

        Raises:
            ValueError: the id width changed (an agent-id actor needs its N), or
                `obs_dim` fits no PoI count for this N and K.
        """
        if self.agent_id and n_agents != self.n_agents:
            raise ValueError(
                f"DeepSetsActor: observations of {n_agents} agents; this actor reads the one-hot "
                f"agent id of N={self.n_agents} agents (an actor without observe_agent_id runs "
                "on any N)")
        return ObservationLayout.from_dim(obs_dim, n_agents, self.n_obstacles, self.agent_id)

    def forward(self, obs: Tensor) -> Tensor:
        """Outputs `[..., N, out_features]` from observations `[..., N, obs_dim]`."""
        parts = self.layout(obs.shape[-1], obs.shape[-2]).split(obs)
        poi = _with_distance(parts["poi_position"], parts["poi_remaining"].unsqueeze(-1))
        uav = _with_distance(parts["other_position"], parts["other_velocity"])
        obstacle = _with_distance(parts["obstacle_position"])
        features = [
            parts["own_position"], parts["own_velocity"],
            masked_pool(self.phi_poi(poi), parts["poi_remaining"] > 0),
            masked_pool(self.phi_uav(uav), parts["other_known"] > 0.5),
            masked_pool(self.phi_obstacle(obstacle), parts["obstacle_visible"] > 0.5),
        ]
        if self.agent_id:
            features.append(parts["agent_id"])
        return self.rho(torch.cat(features, -1))


def make_deepsets_actor_net(env, cfg, activation_class: type[nn.Module] = nn.ReLU) -> DeepSetsActor:
    """The `DeepSetsActor` for `env`'s config and `cfg`'s sizes (`hidden`, `depth`;
    every $\\phi$ is `hidden // 8` wide, at least 32)."""
    e = env.config
    act_dim = env.full_action_spec_unbatched["agents", "action"].shape[-1]
    return DeepSetsActor(e.n_agents, e.n_obstacles, e.observe_agent_id, out_features=act_dim,
                         num_cells=cfg.hidden, depth=cfg.depth, item_cells=max(32, cfg.hidden // 8),
                         activation_class=activation_class, device=torch.device(cfg.device))


def validate_actor_encoder(cfg, fail: Callable[[str, str], None]) -> None:
    """Check `cfg.actor_encoder` against the rest of a `TrainConfig` (`fail(field, msg)`)."""
    from . import get_algorithm

    if cfg.actor_encoder not in ACTOR_ENCODERS:
        fail("actor_encoder", f"accepted values: {', '.join(map(repr, ACTOR_ENCODERS))}")
    if cfg.actor_encoder != "deepsets":
        return
    if not get_algorithm(cfg.algo).supports_continuous_actions():
        fail("actor_encoder", f"algo {cfg.algo!r} has no actor network (use 'mlp')")
    if not cfg.share_params:
        fail("actor_encoder", "the deepsets actor shares its parameters across agents: "
                              "set share_params=true")
    frame = make_config(cfg.scenario, **cfg.env_overrides).observation_frame
    if frame != "relative":
        fail("actor_encoder", f"the deepsets actor encodes offsets from the observing UAV: set "
                              f"env.observation_frame=relative (it is {frame!r})")


def fit_policy_to_env(policy: nn.Module, config: CoverageConfig) -> None:
    """Make a trained policy's actor read `config`'s observations, or say why it cannot.

    A `DeepSetsActor` runs on any M and K (it is pointed at `config`'s K, in place);
    with the agent id observed it needs its N. A `MultiAgentMLP` actor needs the
    observation size it was trained on (the same N, M and K).

    Raises:
        ValueError: the observation of `config` does not fit the actor; the message
            says which sizes it needs.
    """
    layout = ObservationLayout.from_config(config)
    for net in policy.modules():
        if isinstance(net, DeepSetsActor):
            if net.agent_id != config.observe_agent_id:
                raise ValueError(
                    f"the policy's deepsets actor was trained with observe_agent_id={net.agent_id}; "
                    f"this env has observe_agent_id={config.observe_agent_id}")
            if config.observation_frame != "relative":
                raise ValueError("the policy's deepsets actor needs observation_frame=relative")
            net.set_obstacles(config.n_obstacles)
            net.layout(layout.dim, config.n_agents)
            return
        if isinstance(net, MultiAgentMLP):
            if (net.n_agent_inputs, net.n_agents) != (layout.dim, config.n_agents):
                raise ValueError(
                    f"the policy's MLP actor reads {net.n_agents} agents x {net.n_agent_inputs} "
                    f"observation dims; this env gives {config.n_agents} x {layout.dim} (N="
                    f"{config.n_agents}, M={config.n_pois}, K={config.n_obstacles}): an MLP actor "
                    "runs only with the N, M and K it was trained on (train with "
                    "actor_encoder=deepsets for one that runs on any M and K)")
            return
