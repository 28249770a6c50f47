"""One UAV's deterministic actor as a plain `nn.Module` (no TensorDict, no vmap).

A trained MADDPG / MARLSP policy is a TorchRL `TensorDictSequential`: a
`MultiAgentMLP` (`observation -> param`), a `TanhModule` (`param -> velocity
command` or `-> action`) and, for the paper's velocity output (Section V-C), the
`VelocityHead` that turns the desired velocity
into the acceleration tracking it in one step. `AgentActor` is that chain for
*one* agent: with shared parameters every agent has the same weights, with per-agent
parameters it holds agent `i`'s slice. It is what `UAVController`
runs and what `export_actor` exports.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import Tensor, nn
from torchrl.modules import MultiAgentMLP, TanhModule

from ..envs.config import CoverageConfig
from ..envs.model import velocity_tracking_acceleration

__all__ = ["AgentActor", "ActorSpec", "plain_mlp"]

GROUP = "agents"
OUTPUTS = ("velocity", "acceleration")


@dataclass(frozen=True)
class ActorSpec:
    """What an `AgentActor` computes, in numbers a deployment needs.

    Attributes:
        obs_dim: length of the observation vector (`ObservationLayout.dim`).
        output: `"velocity"` (tanh desired velocity, tracked by an acceleration) or
            `"acceleration"` (tanh acceleration).
        dt: control period [s] of the velocity head.
        v_max: speed bound [m/s] of the velocity head.
        u_max: acceleration bound [m/s^2] of the velocity head.
        agent: the agent whose weights the actor holds.
        shared: the policy shares its parameters across agents.
    """

    obs_dim: int
    output: str
    dt: float
    v_max: float
    u_max: float
    agent: int
    shared: bool

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def plain_mlp(mlp: MultiAgentMLP, agent: int, *, allow_centralized: bool = False) -> nn.Sequential:
    """Agent `agent`'s network of a `MultiAgentMLP` as a plain `nn.Sequential`.

    With shared parameters every agent gets the same weights. A centralised network
    (a MADDPG critic) is refused unless `allow_centralized`: its input is then the
    concatenation of all agents' inputs.
    """
    if mlp.centralized and not allow_centralized:
        raise ValueError(
            "AgentActor: the policy network is centralised; an actor must be decentralised"
        )
    params = mlp.params if mlp.share_params else mlp.params[agent]
    flat = {k: v.detach() for k, v in params.flatten_keys(".").items()}
    layers: list[nn.Module] = []
    for name, child in mlp._empty_net.named_children():
        if isinstance(child, nn.Linear):
            w = flat[f"{name}.weight"]
            b = flat.get(f"{name}.bias")
            lin = nn.Linear(
                w.shape[1], w.shape[0], bias=b is not None, dtype=w.dtype, device=w.device
            )
            with torch.no_grad():
                lin.weight.copy_(w)
                if b is not None:
                    lin.bias.copy_(b)
            layers.append(lin)
        elif any(True for _ in child.parameters(recurse=True)) or any(
            True for _ in child.buffers(recurse=True)
        ):
            raise ValueError(
                f"AgentActor: layer {name!r} ({type(child).__name__}) has parameters; only Linear "
                "layers and parameter-free activations are supported"
            )
        else:
            layers.append(copy.deepcopy(child))
    return nn.Sequential(*layers)


class AgentActor(nn.Module):
    """One agent's deterministic policy: `(observation, velocity) -> acceleration`.

    Computes exactly what the TorchRL policy computes for that agent:
    `param = MLP(o_i)`, `c = low + (high - low) (tanh(param) + 1) / 2` and, for the
    velocity output, `u = clip(clip(c, v_max) - v_i) / dt, u_max)` (norm clips), else
    `u = c`.

    Args:
        mlp: the agent's network `[..., obs_dim] -> [..., 2]`.
        low: `[2]` lower bound of the tanh map.
        high: `[2]` upper bound of the tanh map.
        spec: the `ActorSpec`.

    Examples:
        >>> actor = AgentActor.from_policy(policy, agent=0)  # doctest: +SKIP
        >>> actor(torch.zeros(5, actor.spec.obs_dim), torch.zeros(5, 2)).shape  # doctest: +SKIP
        torch.Size([5, 2])
    """

    def __init__(self, mlp: nn.Module, low: Tensor, high: Tensor, spec: ActorSpec) -> None:
        super().__init__()
        if spec.output not in OUTPUTS:
            raise ValueError(
                f"AgentActor: output={spec.output!r}; accepted values: {list(OUTPUTS)}"
            )
        self.mlp = mlp
        self.register_buffer("low", low.detach().clone().reshape(2))
        self.register_buffer("high", high.detach().clone().reshape(2))
        self.spec = spec
        self.dt, self.v_max, self.u_max = spec.dt, spec.v_max, spec.u_max
        self.velocity_output = spec.output == "velocity"

    def forward(self, observation: Tensor, velocity: Tensor) -> Tensor:
        """Acceleration `[..., 2]` from `observation [..., obs_dim]` and `velocity [..., 2]`."""
        param = self.mlp(observation)
        c = self.low + (self.high - self.low) * (param.tanh() + 1) / 2
        if self.velocity_output:
            return velocity_tracking_acceleration(c, velocity, self.dt, self.v_max, self.u_max)
        return c

    @classmethod
    def from_policy(
        cls, policy: TensorDictSequential, agent: int, config: CoverageConfig | None = None
    ) -> AgentActor:
        """Agent `agent`'s actor from a MADDPG / MARLSP policy.

        Args:
            policy: the deterministic policy (`TrainedPolicy.policy` or
                `AlgorithmParts.policy`): `MultiAgentMLP` -> `TanhModule` [->
                `VelocityHead`].
            agent: the agent index in `[0, n_agents)`.
            config: the env config; only used to check that the network fits it.

        Raises:
            ValueError: for a policy of another structure (e.g. IQL's Q-network), an agent
                index out of range, or a network that does not fit `config`.
        """
        mods = list(policy.module) if isinstance(policy, TensorDictSequential) else [policy]
        if (
            not mods
            or not isinstance(mods[0], TensorDictModule)
            or not isinstance(mods[0].module, MultiAgentMLP)
        ):
            raise ValueError(
                "AgentActor.from_policy: expected a MADDPG/MARLSP policy whose first module is a "
                f"MultiAgentMLP, got {type(policy).__name__} starting with "
                f"{type(mods[0].module if mods and hasattr(mods[0], 'module') else None).__name__}"
            )
        mlp: MultiAgentMLP = mods[0].module
        n = mlp.n_agents
        if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent < n:
            raise ValueError(f"AgentActor.from_policy(agent={agent!r}): must be an int in [0, {n})")
        if len(mods) < 2 or not isinstance(mods[1], TanhModule):
            raise ValueError(
                "AgentActor.from_policy: expected a TanhModule after the MultiAgentMLP"
            )
        tanh = mods[1]
        if tanh.clamp:
            raise ValueError(
                "AgentActor.from_policy: a TanhModule with clamp=True is not supported"
            )
        out_key = tanh.out_keys[0]
        name = out_key if isinstance(out_key, str) else "_".join(out_key)
        low = getattr(tanh, f"{name}_low").detach()
        high = getattr(tanh, f"{name}_high").detach()
        if low.dim() >= 2:  # a per-agent action spec [N, 2]
            low, high = low[agent], high[agent]
        low, high = low.expand(2), high.expand(2)
        if len(mods) >= 3:
            head = mods[2].module
            if not all(hasattr(head, a) for a in ("dt", "v_max", "u_max")):
                raise ValueError(
                    f"AgentActor.from_policy: unknown third module {type(head).__name__}; expected "
                    "the VelocityHead"
                )
            output, dt, v_max, u_max = (
                "velocity",
                float(head.dt),
                float(head.v_max),
                float(head.u_max),
            )
        else:
            output, dt, v_max, u_max = "acceleration", 0.0, 0.0, 0.0
        net = plain_mlp(mlp, agent)
        spec = ActorSpec(
            obs_dim=int(mlp.n_agent_inputs),
            output=output,
            dt=dt,
            v_max=v_max,
            u_max=u_max,
            agent=agent,
            shared=bool(mlp.share_params),
        )
        if config is not None:
            from ..envs.observation import ObservationLayout

            want = ObservationLayout.from_config(config).dim
            if spec.obs_dim != want or n != config.n_agents:
                raise ValueError(
                    f"AgentActor.from_policy: the network takes {spec.obs_dim} inputs for {n} agents, "
                    f"the config's observation has {want} dims for {config.n_agents} agents"
                )
        dtype = next(net.parameters()).dtype
        low, high = low.to(dtype), high.to(dtype)
        return cls(net, low, high, spec).eval()
