"""The per-UAV controller of the physical experiment (paper Section V-D), in software.

One `UAVController` runs on one UAV. Each control period it takes what that UAV
knows (its own state, the states of the UAVs it hears from, the obstacles it senses,
the PoIs), builds the observation exactly as the env does, runs that UAV's actor and
the *decentralized* CBF shield, and returns a safe acceleration and the velocity
setpoint `v + dt u` that a ROS / PX4 bridge forwards to the flight controller.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..envs.config import CoverageConfig, make_config
from ..envs.observation import ObservationLayout
from ..shield.spec import ShieldSpec
from .actor import AgentActor
from .export import ExportedActor, is_exported_file, load_exported_actor
from .local import local_observation, other_agents

__all__ = ["UAVController", "ControlOutput"]

ArrayLike = Tensor | np.ndarray | Sequence[float] | Sequence[Sequence[float]]


@dataclass
class ControlOutput:
    """What `UAVController.step` returns for one UAV and one control period.

    Attributes:
        acceleration: `[2]` the safe acceleration u_i [m/s^2] (hold for `dt`).
        velocity_setpoint: `[2]` `v_i + dt u_i` [m/s], the velocity at the end of
            the period; what a velocity-controlled flight stack tracks.
        intervened: the shield changed the policy's acceleration.
        fallback: the shield's certificate pulled the action back towards the stop
            action `-v_i/dt` (or the state was already unsafe, or an input was
            non-finite); the output is safe, but not the closest safe action.
        nominal: `[2]` the policy's own acceleration.
        observation: `[obs_dim]` the observation the policy saw.
        info: the shield's diagnostics (`time`, `solve_time`, `n_qp`, ...) and
            `team`: the agent indices of the local team the shield saw.
    """

    acceleration: Tensor
    velocity_setpoint: Tensor
    intervened: bool
    fallback: bool
    nominal: Tensor
    observation: Tensor
    info: dict[str, Any] = field(default_factory=dict)


def _as_tensor(name: str, value: Any, shape: tuple[int, ...], dtype: torch.dtype) -> Tensor:
    try:
        t = torch.as_tensor(value, dtype=dtype)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"UAVController.step: {name} is not a numeric array: {exc}") from exc
    if tuple(t.shape) != shape:
        raise ValueError(
            f"UAVController.step: {name} must have shape {shape}, got {tuple(t.shape)}"
        )
    return t


def _trained_config(trained: Any) -> CoverageConfig:
    """The env config of a trained policy, as evaluation rebuilds it (scenario + overrides).

    Warns if it differs from the config stored in the checkpoint (a preset that changed
    since training): the fields that differ are named.
    """
    tcfg = trained.config
    config = make_config(tcfg.scenario, **tcfg.env_overrides)
    stored = trained.checkpoint.get("env_config") if isinstance(trained.checkpoint, dict) else None
    if isinstance(stored, Mapping):
        now = config.to_dict()
        diff = sorted(
            k
            for k, v in stored.items()
            if k in now
            and (list(v) if isinstance(v, tuple) else v)
            != (list(now[k]) if isinstance(now[k], tuple) else now[k])
        )
        if diff:
            warnings.warn(
                f"UAVController: {trained.path} was trained with a different env config in "
                f"{diff}; using the current scenario {tcfg.scenario!r} + env_overrides (pass "
                "config=... to override)",
                stacklevel=3,
            )
    return config


def _load(path: Path, device: str, load_trained) -> Any:
    """An `export_actor` file or a training checkpoint (`load_trained`) at `path`."""
    if is_exported_file(path):
        return load_exported_actor(path)
    return load_trained(path, device=device)


class UAVController:
    """One UAV's policy + decentralized CBF shield, on plain tensors.

    The shield is `CBFShield.from_spec` of the config in
    `mode="decentralized"` for the *local team*: this UAV and the neighbours it knows
    (in index order). In decentralized mode every agent's QP and certificate use only
    the state (no other agent's action), so the output equals agent `i`'s row of the
    team-level decentralized shield whenever the UAV knows the agents within `R_c`
    and their near neighbours (see `docs/deployment.md`).

    Args:
        policy: a checkpoint path (`runs/<run>/checkpoints/last.pt`), a file of
            `export_actor` (or its `ExportedActor`), a
            `TrainedPolicy`, a MADDPG/MARLSP
            `TensorDictSequential` policy, or an `AgentActor`.
        agent: this UAV's index `i` in `[0, n_agents)` (its slot in the team; with
            per-agent parameters it picks agent `i`'s weights).

    Keyword Args:
        config: the env config (required for a bare policy or an `AgentActor`;
            taken from the checkpoint or the exported file otherwise).
        backend: the QP backend name (default: the run's `shield_backend`, else
            `"torch"`).
        shield_options: `ShieldSpec` fields other than `mode` and `backend` (`eta`,
            `boundary`, `sides`, ...); the same on every UAV (default: the run's
            `shield_options`, or those stored by `export_actor`).
        device: where the actor runs.

    Examples:
        >>> ctrl = UAVController("runs/marlsp_a/checkpoints/last.pt", agent=0)  # doctest: +SKIP
        >>> out = ctrl.step(x, v, nbr_x, nbr_v, obstacles, poi_x, poi_remaining)  # doctest: +SKIP
        >>> out.acceleration.shape, out.velocity_setpoint.shape, out.intervened  # doctest: +SKIP
        (torch.Size([2]), torch.Size([2]), False)
    """

    def __init__(
        self,
        policy: Any,
        agent: int,
        *,
        config: CoverageConfig | None = None,
        backend: str | Any | None = None,
        shield_options: Mapping[str, Any] | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        from tensordict.nn import TensorDictSequential

        from ..training.loading import TrainedPolicy, load_trained

        if isinstance(policy, (str, Path)):
            policy = _load(Path(policy), str(device), load_trained)
        if isinstance(policy, ExportedActor):
            if config is None:
                config = policy.config()
            if shield_options is None:
                shield_options = policy.metadata.get("shield_options")
        if isinstance(policy, TrainedPolicy):
            from ..algorithms import get_algorithm

            tcfg = policy.config
            if not get_algorithm(tcfg.algo).supports_continuous_actions():
                raise ValueError(
                    f"UAVController: {policy.path} is a {tcfg.algo!r} policy; only continuous-"
                    "action (acceleration) actors are supported"
                )
            config = config or _trained_config(policy)
            if backend is None:
                backend = tcfg.shield_backend
            if shield_options is None:
                shield_options = tcfg.shield_options
            policy = policy.policy
        if config is None:
            raise ValueError("UAVController: pass config=... (the env config) with a bare policy")
        if not isinstance(config, CoverageConfig):
            raise TypeError(
                f"UAVController: config must be a CoverageConfig, got {type(config).__name__}"
            )
        if config.action_type != "continuous":
            raise ValueError(
                "UAVController: the config has discrete actions; the shield needs accelerations"
            )
        n = config.n_agents
        if isinstance(agent, bool) or not isinstance(agent, int) or not 0 <= agent < n:
            raise ValueError(f"UAVController(agent={agent!r}): must be an int in [0, n_agents={n})")
        if isinstance(policy, TensorDictSequential):
            policy = AgentActor.from_policy(policy, agent, config)
        if not isinstance(policy, (AgentActor, ExportedActor)):
            raise TypeError(
                "UAVController(policy=...) must be a checkpoint or export_actor file, a TrainedPolicy, "
                f"a MADDPG/MARLSP policy, an AgentActor or an ExportedActor, got {type(policy).__name__}"
            )
        if (
            isinstance(policy, ExportedActor)
            and policy.spec.agent != agent
            and not policy.spec.shared
        ):
            raise ValueError(
                f"UAVController(agent={agent}): {policy.path} holds agent {policy.spec.agent}'s "
                "per-agent weights"
            )
        self.layout = ObservationLayout.from_config(config)
        if policy.spec.obs_dim != self.layout.dim:
            raise ValueError(
                f"UAVController: the actor takes {policy.spec.obs_dim} inputs, the config's "
                f"observation has {self.layout.dim}"
            )
        if isinstance(policy, AgentActor):
            self.actor = policy.to(device).eval()
            self.dtype = next(self.actor.parameters()).dtype
        else:
            self.actor, self.dtype = policy, policy.dtype
        self.config = config
        self.agent = agent
        self.others = other_agents(n, agent)
        self.backend = "torch" if backend is None else backend
        self.shield_options = dict(shield_options or {})
        self.device = torch.device(device)
        self._shields: dict[int, Any] = {}
        ShieldSpec.check_keys(self.shield_options, where="UAVController: shield_options",
                              exclude=("mode", "backend"))
        try:  # the whole team's shield now: a bad value fails here, not in flight
            self.shield_spec = ShieldSpec(mode="decentralized", backend=self.backend,
                                          **self.shield_options)
            """The shield's options (decentralized, on `backend`, with `shield_options`)."""
            self.shield(config.n_agents)
        except (TypeError, ValueError) as e:
            raise ValueError(f"UAVController: shield_options={self.shield_options} or "
                             f"backend={self.backend!r} refused: {e}") from e

    # ------------------------------------------------------------------------------
    def shield(self, team_size: int):
        """The decentralized shield for a local team of `team_size` UAVs (cached)."""
        sh = self._shields.get(team_size)
        if sh is None:
            from ..shield import CBFShield

            # the config's radii and bounds; the local team's size may be 1
            sh = CBFShield.from_spec(self.config, self.shield_spec, n_agents=team_size)
            self._shields[team_size] = sh
        return sh

    def _inputs(
        self,
        own_position: ArrayLike,
        own_velocity: ArrayLike,
        neighbour_positions: ArrayLike,
        neighbour_velocities: ArrayLike,
        obstacles: ArrayLike | None,
        poi_positions: ArrayLike,
        poi_remaining: ArrayLike,
        neighbour_known: ArrayLike | None,
    ) -> dict[str, Tensor]:
        cfg = self.config
        n1, m, k = cfg.n_agents - 1, cfg.n_pois, cfg.n_obstacles
        # the state keeps the caller's float precision (float32 / float64); it sets the
        # shield's unsafe tolerance as in CBFShield.filter
        single = (isinstance(own_position, Tensor) and own_position.dtype == torch.float32) or (
            isinstance(own_position, np.ndarray) and own_position.dtype == np.float32
        )
        d = torch.float32 if single else torch.float64
        out = {
            "own_position": _as_tensor("own_position", own_position, (2,), d),
            "own_velocity": _as_tensor("own_velocity", own_velocity, (2,), d),
            "neighbour_positions": _as_tensor(
                "neighbour_positions", neighbour_positions, (n1, 2), d
            ),
            "neighbour_velocities": _as_tensor(
                "neighbour_velocities", neighbour_velocities, (n1, 2), d
            ),
            "obstacles": (
                torch.zeros(0, 2, dtype=d)
                if obstacles is None and k == 0
                else _as_tensor("obstacles", obstacles, (k, 2), d)
            ),
            "poi_positions": _as_tensor("poi_positions", poi_positions, (m, 2), d),
            "poi_remaining": _as_tensor("poi_remaining", poi_remaining, (m,), d),
        }
        for name in ("own_position", "own_velocity", "poi_positions", "poi_remaining"):
            if not bool(torch.isfinite(out[name]).all()):
                raise ValueError(f"UAVController.step: {name} contains NaN or inf")
        finite = torch.isfinite(out["neighbour_positions"]).all(-1) & torch.isfinite(
            out["neighbour_velocities"]
        ).all(-1)
        if neighbour_known is None:
            known = finite
        else:
            known = _as_tensor("neighbour_known", neighbour_known, (n1,), torch.bool)
            bad = known & ~finite
            if bool(bad.any()):
                slots = [self.others[s] for s in bad.nonzero().flatten().tolist()]
                raise ValueError(
                    f"UAVController.step: neighbour_known marks agent(s) {slots} as known but their "
                    "position/velocity is NaN or inf"
                )
        out["neighbour_known"] = known
        return out

    def step(
        self,
        own_position: ArrayLike,
        own_velocity: ArrayLike,
        neighbour_positions: ArrayLike,
        neighbour_velocities: ArrayLike,
        obstacles: ArrayLike | None,
        poi_positions: ArrayLike,
        poi_remaining: ArrayLike,
        *,
        neighbour_known: ArrayLike | None = None,
    ) -> ControlOutput:
        """One control period: observation -> actor -> decentralized shield.

        Args:
            own_position: `[2]` x_i [m].
            own_velocity: `[2]` v_i [m/s].
            neighbour_positions: `[N-1, 2]` x_j for the other agents `j != i` in index
                order (`other_agents`); NaN rows (or
                `neighbour_known = False`) for UAVs this one does not hear from.
            neighbour_velocities: `[N-1, 2]` v_j, same slots.
            obstacles: `[K, 2]` obstacle centres in the env's obstacle order, NaN rows
                for obstacles not sensed; `None` when `K = 0`. Obstacles beyond
                `R_s` of `own_position` are not observed (as in the env) but are
                shielded against.
            poi_positions: `[M, 2]` p_m [m].
            poi_remaining: `[M]` remaining coverage C* - Gamma_N(p_m).

        Keyword Args:
            neighbour_known: `[N-1]` bool, which slots are known (default: the finite
                rows).

        Returns:
            `ControlOutput` (tensors in the actor's dtype).

        Raises:
            ValueError: a shape that does not fit the config, a non-finite own state or
                PoI entry, or a known neighbour with a non-finite state.
            TypeError: an input that is not numeric.
        """
        inp = self._inputs(
            own_position,
            own_velocity,
            neighbour_positions,
            neighbour_velocities,
            obstacles,
            poi_positions,
            poi_remaining,
            neighbour_known,
        )
        cfg, i, dt = self.config, self.agent, self.dtype
        known = inp["neighbour_known"]
        obs = local_observation(
            cfg,
            i,
            inp["own_position"].to(dt),
            inp["own_velocity"].to(dt),
            inp["neighbour_positions"].to(dt),
            inp["neighbour_velocities"].to(dt),
            known,
            inp["obstacles"].to(dt),
            inp["poi_positions"].to(dt),
            inp["poi_remaining"].to(dt),
        ).to(self.device)
        with torch.no_grad():
            vel = inp["own_velocity"].to(device=self.device, dtype=dt)
            nominal = self.actor(obs.unsqueeze(0), vel.unsqueeze(0))[0]
        # the local team: this UAV and its known neighbours, in index order
        team = sorted([i] + [self.others[s] for s in known.nonzero().flatten().tolist()])
        me = team.index(i)
        sd = inp["own_position"].dtype
        x = torch.empty(len(team), 2, dtype=sd)
        v = torch.empty(len(team), 2, dtype=sd)
        for slot, j in enumerate(team):
            if j == i:
                x[slot], v[slot] = inp["own_position"], inp["own_velocity"]
            else:
                s = self.others.index(j)
                x[slot], v[slot] = inp["neighbour_positions"][s], inp["neighbour_velocities"][s]
        # the other agents' nominal never enters this agent's decentralized QP: use their stop action
        u = (-v / cfg.dt).to(torch.float64)
        u[me] = nominal.to(torch.float64).cpu()
        obst = inp["obstacles"]
        obst = obst[torch.isfinite(obst).all(-1)] if cfg.n_obstacles else None
        shield = self.shield(len(team))
        res = shield.filter(
            u.unsqueeze(0),
            x.unsqueeze(0),
            v.unsqueeze(0),
            None if obst is None else obst.unsqueeze(0),
        )
        acc = res.action[0, me]
        fallback_agent = res.info.get("fallback_agent")
        fb = bool(fallback_agent[0, me]) if fallback_agent is not None else bool(res.fallback[0, 0])
        info = {k: res.info[k] for k in ("time", "solve_time", "n_qp") if k in res.info}
        info["team"] = team
        return ControlOutput(
            acceleration=acc.to(dt),
            velocity_setpoint=(inp["own_velocity"] + cfg.dt * acc).to(dt),
            intervened=bool(res.intervened[0, me, 0]),
            fallback=fb,
            nominal=nominal.cpu(),
            observation=obs.cpu(),
            info=info,
        )

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(agent={self.agent}, n_agents={self.config.n_agents}, "
            f"obs_dim={self.layout.dim}, actor={self.actor.spec.output!r}, backend={self.backend!r})"
        )
