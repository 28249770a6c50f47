r"""A bounded model error the shield can be made robust to (`CBFShield(disturbance=...)`).

The exact model (`DoubleIntegrator`) is $x_{k+1} = x_k + \Delta t\, v_k$,
$v_{k+1} = v_k + \Delta t\, u_k$. The disturbed one adds, per agent and step, unknown
terms of bounded norm,

$$
x_{k+1} = x_k + \Delta t\, v_k + w^x_k, \qquad
v_{k+1} = v_k + \Delta t\, u_k + w^v_k, \qquad
\|w^x_k\| \le \delta_p, \quad \|w^v_k\| \le \delta_v ,
$$

(linear drag $-\Delta t\, c\, v_k$ is a velocity term of norm at most
$\Delta t\, c\, v_{max}$: add it to $\delta_v$), and optionally a one-step actuation
delay: the action applied at step $k$ is the one certified at step $k - 1$.

What the shield's barriers need is the error of its one-step prediction of the
velocity-compensated position $\xi = x + \Delta t\, v$ and of the velocity
(`Disturbance.errors`):

- no delay: $\xi_{k+1} = \hat\xi_{k+1}(u) + w^x_k + \Delta t\, w^v_k$ and
  $v_{k+1} = \hat v_{k+1}(u) + w^v_k$, so
  $\epsilon_\xi = \delta_p + \Delta t\, \delta_v$, $\epsilon_v = \delta_v$;
- delay: the shield certifies the action applied one step later from the state it
  predicts with the pending action (`CBFShield(disturbance=Disturbance(delay=True))`
  reads it at `pending_key`); that prediction adds one more step of disturbance and its
  velocity error acts twice on $\xi$:
  $\epsilon_\xi = 2\delta_p + 3 \Delta t\, \delta_v$, $\epsilon_v = 2 \delta_v$.

A pairwise quantity ($\xi_i - \xi_j$) has twice the agent's error. docs/shield.md
("Robust margins") derives how every barrier is tightened by it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from safe_coverage.shield._checks import check_positive

__all__ = ["Disturbance"]


@dataclass(frozen=True)
class Disturbance:
    r"""The bound on the model error, per agent and step.

    Args:
        position: $\delta_p$ [m], the bound on $\|w^x\|$.
        velocity: $\delta_v$ [m/s], the bound on $\|w^v\|$ (drag included).
        delay: the env applies the previous step's certified action (one-step
            actuation delay).

    Raises:
        ValueError: naming the field, for a negative or non-finite bound or a
            non-bool `delay`.

    Examples:
        >>> Disturbance(position=0.01, velocity=0.02).errors(dt=0.5)
        (0.02, 0.02)
        >>> Disturbance(position=0.01, velocity=0.02, delay=True).errors(dt=0.5)
        (0.05, 0.04)
    """

    position: float = 0.0
    velocity: float = 0.0
    delay: bool = False

    def __post_init__(self) -> None:
        for name in ("position", "velocity"):
            object.__setattr__(
                self, name, check_positive("Disturbance", name, getattr(self, name), allow_zero=True)
            )
        if not isinstance(self.delay, bool):
            raise ValueError(f"Disturbance.delay={self.delay!r}: must be True or False")

    @property
    def active(self) -> bool:
        """Whether the shield needs robust margins or the delayed prediction."""
        return self.position > 0 or self.velocity > 0 or self.delay

    def errors(self, dt: float) -> tuple[float, float]:
        r"""`(eps_xi, eps_v)`: the bounds on one agent's prediction error of $\xi$ [m] and of
        $v$ [m/s] (see the module docstring)."""
        dp, dv = self.position, self.velocity
        if self.delay:
            return 2.0 * dp + 3.0 * dt * dv, 2.0 * dv
        return dp + dt * dv, dv

    def check(self, dt: float, v_max: float) -> None:
        """Refuse a bound the shield cannot be robust to.

        Raises:
            ValueError: naming `Disturbance.velocity` where the velocity error reaches
                `v_max` (the tightened speed disc would be empty, and with it the stop
                action's disc).
        """
        _, ev = self.errors(dt)
        if ev >= v_max:
            raise ValueError(
                f"Disturbance.velocity={self.velocity!r}: the velocity error "
                f"{'2 * velocity' if self.delay else 'velocity'} = {ev:g} must stay below "
                f"v_max = {v_max:g} (the speed limit is tightened to v_max minus it)"
            )
        if not math.isfinite(ev):
            raise ValueError(f"Disturbance.velocity={self.velocity!r}: must be finite")
