"""Write your own constraint builder: a circular no-fly zone.

A constraint builder is one small class: subclass ``ConstraintBuilder``, say whether its
conditions involve one agent (``coupling = "agent"``) or a pair (``"pair"``), and
implement two methods:

- ``linearize(state) -> Rows``: linear rows ``g . u <= h`` for the QP, the first-order
  expansion of the discrete-time CBF condition at the stop action ``u_stop = -v / dt``;
- ``margin(state, u)``: the *exact* condition
  ``h(xi_{k+1}(u)) - (1 - eta) h(xi_k)`` at any ``u``, which the shield's certificate
  checks (and pulls the action back towards ``u_stop`` where it fails).

Here the barrier is ``h(xi_i) = ||xi_i - c||^2 - r^2`` (stay outside the disc of radius
``r`` around ``c``) on the velocity-compensated position ``xi = x + dt v``. It is convex
in ``u``, so the linear row is conservative. Since ``x_{k+1} = xi_k``, the true positions
stay outside the disc at every step.

The gradient baseline flies straight through the zone to reach the PoIs there; behind a
``CBFShield`` built with the explicit constructor (the paper's collision and
connectivity barriers, the speed and acceleration bounds, and the zone) no UAV enters it.

Run ``python examples/custom_constraint.py`` (``--smoke`` for the small CI budget).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

from safe_coverage.envs import CoverageEnv  # noqa: E402
from safe_coverage.evaluation import aggregate, first_episode_end, run_episodes  # noqa: E402
from safe_coverage.policies import GradientCoveragePolicy  # noqa: E402
from safe_coverage.shield import (  # noqa: E402
    CBFShield,
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    DoubleIntegrator,
    InputBound,
    Rows,
    ShieldState,
    VelocityLimit,
)
from safe_coverage.viz import episode_arrays  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--out", default="out/img",
                    help="folder for the picture (default out/img; the pages show docs/img)")
parser.add_argument("--mode", default="joint", choices=["joint", "decentralized"])
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
num_envs, steps = (8, 60) if smoke else (64, 150)
torch.set_num_threads(1)


# --- the builder: one class -----------------------------------------------------------------
class NoFlyZone(ConstraintBuilder):
    """Keep every UAV outside the disc of ``radius`` [m] around ``center`` (one row per UAV)."""

    name = "no_fly"
    coupling = "agent"  # each condition involves one agent
    convex = True  # h is convex in u: the linear row is conservative

    def __init__(self, center: tuple[float, float], radius: float, *, eta: float = 0.5):
        super().__init__(eta=eta)
        self.register_buffer("center", torch.as_tensor(center, dtype=torch.float64))
        self.radius = float(radius)

    def _h(self, xi: torch.Tensor) -> torch.Tensor:  # [B, N, 2] -> [B, N, 1]
        return ((xi - self.center.to(xi)) ** 2).sum(-1, keepdim=True) - self.radius**2

    def linearize(self, state: ShieldState) -> Rows:
        # m(u) ~ eta h(xi_k) + dh/dxi . dt^2 (u - u_stop) >= 0   <=>   g . u <= h
        e = state.xi - self.center.to(state.xi)  # [B, N, 2]
        g = (-2 * state.dt2 * e).unsqueeze(-2)  # [B, N, 1, 2]
        h = self.eta * self._h(state.xi) + (g * state.u_stop.unsqueeze(-2)).sum(-1)
        return Rows(g=g, h=h, mask=torch.ones_like(h, dtype=torch.bool), coupling="agent")

    def margin(self, state: ShieldState, u: torch.Tensor) -> torch.Tensor:
        return self._h(state.predict(u)) - (1 - self.eta) * self._h(state.xi)


# --- the env and the shield, built explicitly ----------------------------------------------------
CENTER, RADIUS = (14.0, 10.0), 2.0  # 2 m from the start square's edge (it spans 8.5..11.5)
# The shield certifies every barrier exactly in float64 on the state it reads, and lets a
# barrier approach 0 geometrically (rate eta). The env keeps its state in float32 (~1e-6 m
# of rounding at 10 m) and checks its limits strictly, so a UAV the shield holds exactly
# *at* a boundary can be reported 1e-7 m across it. As CBFShield.for_env does, keep every
# barrier a millimetre inside the env's limits (and count neighbours up to the true R_c).
MARGIN = 1e-3


def make_env() -> CoverageEnv:
    return CoverageEnv(scenario="a", num_envs=num_envs, seed=0, max_steps=steps)


base = make_env()
cfg = base.config
shield = CBFShield(
    [
        CollisionBuilder(cfg.uav_radius + MARGIN / 2, neighbour_radius=cfg.comm_radius),
        # Lemma 2 (critical robots suffice) needs v_max <= (R_c - R_eps) / (6 dt), which the
        # defaults meet with equality: shrink the near radius R_eps by the margin too
        ConnectivityBuilder(
            cfg.comm_radius - MARGIN, cfg.near_radius - MARGIN, neighbour_radius=cfg.comm_radius
        ),
        NoFlyZone(CENTER, RADIUS + MARGIN),
        VelocityLimit(cfg.v_max),
        InputBound(cfg.u_max),
    ],
    dynamics=DoubleIntegrator(dt=cfg.dt, v_max=cfg.v_max, u_max=cfg.u_max),
    n_agents=cfg.n_agents,
    mode=args.mode,
    backend="daqp",
    obstacle_key=None,  # scenario (a) has no obstacles
)
print(shield)

policy = GradientCoveragePolicy(cfg)
plain_metrics, plain = run_episodes(make_env(), policy)
safe_metrics, safe = run_episodes(TransformedEnv(base, shield), policy)


def zone_distance(rollout) -> torch.Tensor:
    """Distance of every UAV to the zone's centre after every step, ``[B, T, N]``."""
    x = rollout["next", "agents", "position"].double()
    return (x - torch.tensor(CENTER, dtype=torch.float64)).norm(dim=-1)


d_plain, d_safe = zone_distance(plain), zone_distance(safe)
inside_plain = (d_plain < RADIUS).any(-1).float().mean().item()
print(f"\nno-fly zone: centre {CENTER}, radius {RADIUS} m; {num_envs} episodes x {steps} steps")
print(
    f"  without shield: a UAV inside on {inside_plain:.3f} of the steps, "
    f"closest {d_plain.min().item():.3f} m from the centre"
)
print(f"  with shield:    closest {d_safe.min().item():.4f} m from the centre")
for name, m in (("without shield", plain_metrics), ("with shield", safe_metrics)):
    agg = aggregate(m)
    print(
        f"  {name:15s} coverage {agg['coverage_rate']['mean']:.3f}, "
        f"collision episodes {agg['collision_episode']['mean']:.3f}, "
        f"connected episodes {agg['connectivity_episode']['mean']:.3f}"
    )

# --- the claims ---------------------------------------------------------------------------------
assert inside_plain > 0, "the baseline should cross the zone (otherwise this proves nothing)"
assert (d_safe >= RADIUS).all(), f"a UAV entered the no-fly zone: {d_safe.min().item():.6f} m"
assert not safe["next", "collision"].any(), "collision behind the shield"
if args.mode == "joint":
    assert safe["next", "connected"].all(), "the joint shield must keep the team connected"
assert (safe_metrics["coverage_rate"] > 0).all(), "the shielded team must still cover PoIs"

# --- picture: an episode that crosses the zone without the shield, with and without it ---------
first = torch.arange(steps) <= first_episode_end(plain).unsqueeze(1)  # [B, T]
show = int(((d_plain < RADIUS).any(-1) & first).any(-1).nonzero()[0])
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
fig, axes = plt.subplots(1, 2, figsize=(10, 5), sharey=True)
for ax, rollout, title in (
    (axes[0], plain, "gradient baseline"),
    (axes[1], safe, "gradient baseline + shield with NoFlyZone"),
):
    arr = episode_arrays(rollout, show)
    ax.add_patch(plt.Circle(CENTER, RADIUS, color="tab:red", alpha=0.25, label="no-fly zone"))
    ax.scatter(*arr["poi"].T, s=14, c="black", label="PoI")
    for i in range(cfg.n_agents):
        ax.plot(*arr["positions"][:, i].T, lw=1.2)
    ax.set_xlim(0, cfg.area_size)
    ax.set_ylim(0, cfg.area_size)
    ax.set_aspect("equal")
    ax.set_title(f"{title}, episode {show}", fontsize=10)
axes[0].legend(loc="upper left", fontsize=8)
fig.tight_layout()
fig.savefig(out / "custom_constraint.png", dpi=100)
print(f"wrote {out / 'custom_constraint.png'}")
