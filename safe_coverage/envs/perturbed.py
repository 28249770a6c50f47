r"""The coverage task with a bounded model error: noise, drag and an actuation delay.

`PerturbedCoverageEnv` is `CoverageEnv` whose UAVs do not follow the exact double
integrator of eq. (4). Per agent and step,

$$
x_{k+1} = x_k + \Delta t\, v_k + w^x_k, \qquad
v_{k+1} = \mathrm{clip}_{v_{max}}\big(v_k + \Delta t\,(a_k - c\, v_k) + w^v_k\big),
$$

with $w^x_k$, $w^v_k$ uniform in the discs of radius `position_noise` and
`velocity_noise` (drawn from the env's generator), linear drag $c$ = `drag` [1/s],
and $a_k$ the applied acceleration: the step's action, or with `actuation_delay` the
previous step's (zero after a reset). The env then reports, at
`("agents", "action_pending")`, the action it applies at its next step, which a shield
with `Disturbance(delay=True)` reads. Safety flags, rewards and observations are those
of `CoverageEnv`, on the true (perturbed) state.

The drag term is a velocity error of norm at most $\Delta t\, c\, v_{max}$;
`disturbance_bound` gives the bound a robust shield needs
(`CBFShield.for_env(env, disturbance=Disturbance(**env.disturbance_bound()))`).
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Unbounded

from .config import ConfigError, CoverageConfig
from .coverage_env import AGENTS, CoverageEnv
from .model import clip_norm

__all__ = ["PerturbedCoverageEnv", "PENDING_KEY", "disc_noise"]

#: Where an env with an actuation delay reports the action it applies next.
PENDING_KEY = (AGENTS, "action_pending")


def disc_noise(
    radius: float, shape: tuple[int, ...], generator: torch.Generator, like: torch.Tensor
) -> torch.Tensor:
    r"""`[*shape, 2]` vectors uniform in the disc of `radius` (density uniform in area:
    $r = R \sqrt{U_1}$, $\theta = 2\pi U_2$), on `like`'s device and dtype."""
    u = torch.rand(*shape, 2, generator=generator, device=like.device, dtype=like.dtype)
    r = radius * u[..., 0].sqrt()
    theta = (2 * math.pi) * u[..., 1]
    return torch.stack((r * theta.cos(), r * theta.sin()), -1)


def _check_bound(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ConfigError(f"PerturbedCoverageEnv.{name}={value!r}: must be a non-negative finite number")
    return float(value)


class PerturbedCoverageEnv(CoverageEnv):
    """`CoverageEnv` with bounded position / velocity noise, linear drag and an optional
    one-step actuation delay (see the module docstring).

    Args:
        config: a `CoverageConfig`; default: scenario `"a"`.

    Keyword Args:
        position_noise: radius of the position noise disc $\\delta_p$ [m].
        velocity_noise: radius of the velocity noise disc [m/s].
        drag: linear drag coefficient $c$ [1/s] (`drag * dt < 1`).
        actuation_delay: apply the previous step's action (and report the pending one).
        **kwargs: `CoverageEnv`'s (`scenario`, `num_envs`, `device`, `dtype`, `seed`,
            config overrides).

    Raises:
        ConfigError: naming the field, for a negative or non-finite bound, `drag * dt >= 1`
            or a non-bool `actuation_delay`.

    Examples:
        >>> env = PerturbedCoverageEnv(scenario="a", num_envs=4, seed=0, position_noise=0.01,
        ...                            actuation_delay=True)
        >>> td = env.rollout(3)
        >>> td["agents", "action_pending"].shape
        torch.Size([4, 3, 4, 2])
        >>> env.disturbance_bound()
        {'position': 0.01, 'velocity': 0.0, 'delay': True}
    """

    def __init__(
        self,
        config: CoverageConfig | None = None,
        *,
        position_noise: float = 0.0,
        velocity_noise: float = 0.0,
        drag: float = 0.0,
        actuation_delay: bool = False,
        **kwargs: Any,
    ) -> None:
        self.position_noise = _check_bound("position_noise", position_noise)
        self.velocity_noise = _check_bound("velocity_noise", velocity_noise)
        self.drag = _check_bound("drag", drag)
        if not isinstance(actuation_delay, bool):
            raise ConfigError(
                f"PerturbedCoverageEnv.actuation_delay={actuation_delay!r}: must be True or False"
            )
        self.actuation_delay = actuation_delay
        self._pending: torch.Tensor | None = None
        super().__init__(config, **kwargs)
        if self.drag * self.config.dt >= 1.0:
            raise ConfigError(
                f"PerturbedCoverageEnv.drag={drag!r}: drag * dt must be < 1 (dt = {self.config.dt})"
            )

    def disturbance_bound(self) -> dict[str, Any]:
        r"""The bound of the model error per agent and step, as `Disturbance`'s fields:
        `position` = `position_noise`, `velocity` = `velocity_noise` + $\Delta t\, c\, v_{max}$
        (the drag term), `delay` = `actuation_delay`."""
        cfg = self.config
        return {
            "position": self.position_noise,
            "velocity": self.velocity_noise + cfg.dt * self.drag * cfg.v_max,
            "delay": self.actuation_delay,
        }

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        super()._make_specs()
        if self.actuation_delay:
            spec = self.full_observation_spec_unbatched
            spec[PENDING_KEY] = Unbounded(
                shape=(self.config.n_agents, 2), device=self.device, dtype=self.dtype
            )
            self.full_observation_spec_unbatched = spec

    # ------------------------------------------------------------------ dynamics
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        if self.actuation_delay:
            B, N = self.batch_size[0], self.config.n_agents
            zero = torch.zeros(B, N, 2, device=self.device, dtype=self.dtype)
            mask = None
            if tensordict is not None and "_reset" in tensordict.keys() and self._pending is not None:
                mask = tensordict.get("_reset").reshape(B)
            self._pending = zero if mask is None else torch.where(mask.view(B, 1, 1), zero, self._pending)
        return super()._reset(tensordict, **kwargs)

    def _integrate(
        self, pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cfg, gen = self.config, self._generator
        if self.actuation_delay:
            applied, self._pending = self._pending, u
        else:
            applied = u
        lead = tuple(pos.shape[:-1])
        new_pos = pos + cfg.dt * vel
        if self.position_noise:
            new_pos = new_pos + disc_noise(self.position_noise, lead, gen, pos)
        new_vel = vel + cfg.dt * applied
        if self.drag:
            new_vel = new_vel - (cfg.dt * self.drag) * vel
        if self.velocity_noise:
            new_vel = new_vel + disc_noise(self.velocity_noise, lead, gen, vel)
        return new_pos, clip_norm(new_vel, cfg.v_max)

    def _observe(self, pos: torch.Tensor, vel: torch.Tensor, s: dict | None = None,
                 poi_sqdist: torch.Tensor | None = None) -> dict:
        out = super()._observe(pos, vel, s, poi_sqdist)
        if self.actuation_delay:
            pending = self._pending
            if pending is None:
                pending = torch.zeros_like(pos)
            out[AGENTS].set("action_pending", pending.clone())
        return out
