"""The discrete-time double integrator the shield predicts with (paper eq. 4, 13).

$$
x_{k+1} = x_k + \\Delta t\\, v_k, \\qquad v_{k+1} = v_k + \\Delta t\\, u_k .
$$

The shield reasons on the velocity-compensated position $\\xi = x + \\Delta t\\, v$
(eq. 13), whose one-step prediction is affine in the input,

$$
\\xi_{k+1} = \\xi_k + \\Delta t\\, v_k + \\Delta t^2 u_k ,
$$

and equals $\\xi_k$ under the stop action $u = -v/\\Delta t$ (Remark 4).
Note that $x_{k+1} = \\xi_k$: whatever the shield certifies about $\\xi_k$
holds for the true position one step later.
"""

from __future__ import annotations

from torch import Tensor

from safe_coverage.shield._checks import check_positive

__all__ = ["DoubleIntegrator"]


class DoubleIntegrator:
    """Double-integrator model with speed and acceleration bounds.

    Args:
        dt: control period $\\Delta t$ [s].
        v_max: speed bound $\\|v\\| \\le v_{max}$ [m/s].
        u_max: acceleration bound $\\|u\\| \\le u_{max}$ [m/s^2]; must be
            `>= v_max / dt` so that the stop action is always admissible.

    Raises:
        ValueError: naming the offending field, for a non-positive or non-finite value
            or `u_max < v_max / dt`.

    Examples:
        >>> import torch
        >>> model = DoubleIntegrator(dt=0.5, v_max=1.0, u_max=2.0)
        >>> x, v = torch.zeros(3, 4, 2), torch.ones(3, 4, 2) * 0.5
        >>> model.compensated(x, v).shape  # xi [B, N, 2]
        torch.Size([3, 4, 2])
        >>> u = model.stop_action(v)
        >>> bool((model.predict(model.compensated(x, v), v, u) == model.compensated(x, v)).all())
        True
    """

    def __init__(self, dt: float, v_max: float, u_max: float) -> None:
        for name, value in (("dt", dt), ("v_max", v_max), ("u_max", u_max)):
            check_positive("DoubleIntegrator", name, value)
        if u_max < v_max / dt * (1 - 1e-12):
            raise ValueError(
                f"DoubleIntegrator.u_max={u_max!r}: must be >= v_max / dt = {v_max / dt:g} so that "
                "the stop action u = -v/dt is always admissible"
            )
        self.dt = float(dt)
        self.v_max = float(v_max)
        self.u_max = float(u_max)

    def __repr__(self) -> str:
        return f"DoubleIntegrator(dt={self.dt}, v_max={self.v_max}, u_max={self.u_max})"

    def compensated(self, position: Tensor, velocity: Tensor) -> Tensor:
        """Eq. (13): $\\xi = x + \\Delta t\\, v$, `[..., N, 2]`."""
        return position + self.dt * velocity

    def predict(self, xi: Tensor, velocity: Tensor, action: Tensor) -> Tensor:
        """One-step prediction $\\xi_{k+1} = \\xi_k + \\Delta t v_k + \\Delta t^2 u_k$."""
        return xi + self.dt * velocity + (self.dt * self.dt) * action

    def stop_action(self, velocity: Tensor) -> Tensor:
        """The stop action $u = -v / \\Delta t$ (zero velocity after one step)."""
        return velocity * (-1.0 / self.dt)

    def step(self, position: Tensor, velocity: Tensor, action: Tensor) -> tuple[Tensor, Tensor]:
        """Eq. (4) without clipping: `(x + dt v, v + dt u)`."""
        return position + self.dt * velocity, velocity + self.dt * action
