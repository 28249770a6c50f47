"""The shield on a task it was not written for: VMAS navigation through TorchRL.

`CBFShield` knows nothing about coverage; it reads positions and velocities from
TensorDict keys and assumes a double integrator. VMAS agents are not one: they are
force-driven point masses with drag, integrated with two semi-implicit Euler substeps.
This script

1. records a rollout of TorchRL's ``VmasEnv("navigation", n_agents=4)`` with random
   forces and fits, by least squares, the linear one-step model
   ``x' = x + a v + b F``, ``v' = c v + d F`` (reporting the fit residual);
2. turns the fit into *exact* double-integrator coordinates
   ``z = x + p v``, ``w = q v`` with ``z' = z + dt w`` and ``w' = w + dt u``, where the
   shield's acceleration ``u`` and the VMAS force ``F`` are related by
   ``u = ((c - 1) w + q d F) / dt``;
3. writes a ~40-line TorchRL transform, :class:`VmasDoubleIntegrator`, that exposes
   ``z`` and ``w`` under the shield's keys ``("agents", "position")`` and
   ``("agents", "velocity")`` (read from the VMAS navigation observation layout,
   ``[pos (2), vel (2), pos - goal (2), lidar (12)]``; the script checks them against
   ``env._env.world.agents[i].state``) and maps the shield's acceleration back to a
   force in the inverse direction;
4. adds one constraint builder, :class:`ForceLimit`, so that the shield only picks
   accelerations the bounded VMAS force can produce;
5. runs the same goal-seeking nominal controller over the same seeds with and without
   the shield and counts collisions (true distance below the two agents' radii).

Run ``python examples/vmas_navigation_shield.py`` (``--smoke`` for the small CI
budget). Requires ``vmas`` (``pip install -e ".[vmas]"``).
"""

from __future__ import annotations

import argparse
import logging
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from tensordict import TensorDictBase  # noqa: E402
from torchrl.data import Bounded, Composite, Unbounded  # noqa: E402
from torchrl.envs import Compose, Transform, TransformedEnv, VmasEnv  # noqa: E402
from torchrl.envs.utils import check_env_specs  # noqa: E402

from safe_coverage.shield import (  # noqa: E402
    CBFShield,
    CollisionBuilder,
    ConstraintBuilder,
    DoubleIntegrator,
    Rows,
    ShieldState,
    VelocityLimit,
)

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--out", default="out/img",
                    help="folder for the picture (default out/img; the pages show docs/img)")
parser.add_argument("--envs", type=int, default=None, help="parallel episodes (seeds)")
parser.add_argument("--steps", type=int, default=None, help="steps per episode")
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
num_envs = args.envs or (16 if smoke else 64)
steps = args.steps or (100 if smoke else 250)
torch.set_num_threads(1)
logging.getLogger("torchrl").setLevel(logging.WARNING)  # check_env_specs' INFO line
N, SEED = 4, 0


def make_vmas(n_envs: int, seed: int) -> VmasEnv:
    return VmasEnv(
        "navigation",
        num_envs=n_envs,
        n_agents=N,
        continuous_actions=True,
        max_steps=None,
        seed=seed,
    )


# --- 1. record a rollout with random forces and fit the one-step model ----------------------
# The observation layout of navigation is [pos (2), vel (2), pos - goal (2), lidar (12)].
probe = make_vmas(32, seed=123)
world = probe._env.world
radius = world.agents[0].shape.radius  # 0.1 m
f_max = float(world.agents[0].u_range)  # force bound per axis: 1.0
td0 = probe.reset()
obs0 = td0["agents", "observation"]
state_pos = torch.stack([a.state.pos for a in world.agents], dim=1)
state_vel = torch.stack([a.state.vel for a in world.agents], dim=1)
assert torch.equal(obs0[..., 0:2], state_pos) and torch.equal(obs0[..., 2:4], state_vel), (
    "VMAS observation layout changed: obs[..., 0:4] is no longer (pos, vel)"
)

gen = torch.Generator().manual_seed(0)


def random_force(td: TensorDictBase) -> TensorDictBase:
    shape = td["agents", "observation"].shape[:-1]
    return td.set(("agents", "action"), f_max * (2 * torch.rand(*shape, 2, generator=gen) - 1))


with torch.no_grad():
    rec = probe.rollout(60, random_force, break_when_any_done=False)
x, v = rec["agents", "observation"][..., 0:2], rec["agents", "observation"][..., 2:4]
x1, v1 = (
    rec["next", "agents", "observation"][..., 0:2],
    rec["next", "agents", "observation"][..., 2:4],
)
force = rec["agents", "action"]


def pair_min_distance(pos: torch.Tensor) -> torch.Tensor:
    """Smallest distance between two agents, ``[..., N, 2] -> [...]``."""
    d = torch.cdist(pos.double(), pos.double())
    eye = torch.eye(pos.shape[-2], dtype=torch.bool)
    return d.masked_fill(eye, float("inf")).amin((-1, -2))


# contact forces act only when two agents are closer than 2 r, also at the intermediate
# substep: fit on the steps where every pair stays 0.1 m clear of contact at both ends
free = (pair_min_distance(x) > 2 * radius + 0.1) & (pair_min_distance(x1) > 2 * radius + 0.1)
feat = torch.stack([v, force], -1)[free].reshape(-1, 2).double()  # rows [v_k, F_k] per axis
dx, vnext = (x1 - x)[free].reshape(-1).double(), v1[free].reshape(-1).double()
fit_x, fit_v = torch.linalg.lstsq(feat, dx).solution, torch.linalg.lstsq(feat, vnext).solution
res_x = (feat @ fit_x - dx).abs().max().item()
res_v = (feat @ fit_v - vnext).abs().max().item()
all_feat = torch.stack([v, force], -1).reshape(-1, 2).double()
res_all = (all_feat @ fit_v - v1.reshape(-1).double()).abs().max().item()
(a, b), (c, d) = fit_x.tolist(), fit_v.tolist()
print(f"fit on {int(free.sum())} contact-free agent-steps (of {free.numel()}):")
print(f"  x' = x + {a:.6f} v + {b:.6f} F   (max residual {res_x:.2e} m)")
print(f"  v' = {c:.6f} v + {d:.6f} F       (max residual {res_v:.2e} m/s)")
print(f"  residual on all steps, contacts included: {res_all:.2e} m/s")
# VMAS: dt = 0.1, 2 substeps, drag 0.25 once per step -> a = 0.075, b = 0.0075, c = 0.75, d = 0.1
assert res_x < 1e-5 and res_v < 1e-5, "VMAS dynamics are not linear in (v, F) away from contacts"

# --- 2. exact double-integrator coordinates ----------------------------------------------------
dt = float(world.dt)  # the control period; only dt * q is identifiable
p = -b / d  # removes F from the position update
q = (a + b * (1 - c) / d) / dt  # makes z' = z + dt w
gain = q * d  # w' = c w + gain F   =>   u = ((c - 1) w + gain F) / dt
# the stop action u = -w / dt needs F = -c w / gain: admissible iff |w_k| <= gain f_max / c
v_max = float(gain * f_max / c)
u_max = float((gain * f_max * 2**0.5 + (1 - c) * v_max) / dt)  # largest ||u|| the box allows
# The shield keeps ||z_i - z_j|| >= 2 R at every step. The true positions are x = z - (p/q) w,
# up to |p| / q * v_max away; and VMAS also checks contacts at its intermediate substep
# (world._substeps = 2, a private attribute), where an agent is up to `excursion` from x.
sub_dt, n_sub = dt / world._substeps, world._substeps
excursion = (n_sub - 1) * sub_dt * (c * v_max / q + n_sub * sub_dt * f_max * 2**0.5 / 2)
shield_radius = float(radius + abs(p) / q * v_max + excursion + 1e-3)  # + float32 slack
print(
    f"shield model: dt = {dt}, v_max = {v_max:.4f}, u_max = {u_max:.3f}, "
    f"radius {radius} -> {shield_radius:.4f}"
)


class VmasDoubleIntegrator(Transform):
    """Expose ``z, w`` as the shield's position/velocity; map its acceleration to a force."""

    def __init__(self, p: float, q: float, c: float, gain: float, dt: float, f_max: float):
        super().__init__(
            in_keys=[],
            out_keys=[],
            in_keys_inv=[("agents", "action")],
            out_keys_inv=[("agents", "action")],
        )
        self.p, self.q, self.c, self.gain, self.dt, self.f_max = p, q, c, gain, dt, f_max

    def _call(self, td: TensorDictBase) -> TensorDictBase:
        obs = td.get(("agents", "observation"))
        pos, vel = obs[..., 0:2], obs[..., 2:4]
        td.set(("agents", "position"), pos + self.p * vel)
        td.set(("agents", "velocity"), self.q * vel)
        return td

    def _reset(self, td: TensorDictBase, td_reset: TensorDictBase) -> TensorDictBase:
        return self._call(td_reset)

    def _inv_call(self, td: TensorDictBase) -> TensorDictBase:
        u, w = td.get(("agents", "action")), td.get(("agents", "velocity"))
        force = (self.dt * u + (1 - self.c) * w) / self.gain
        td.set(("agents", "action"), force.clamp(-self.f_max, self.f_max))
        return td

    def transform_observation_spec(self, spec: Composite) -> Composite:
        obs = spec["agents", "observation"]
        for key in ("position", "velocity"):
            spec["agents", key] = Unbounded(
                shape=(*obs.shape[:-1], 2), dtype=obs.dtype, device=obs.device
            )
        return spec

    def transform_action_spec(self, spec: Composite) -> Composite:
        leaf = spec["agents", "action"]  # the policy now acts in shield accelerations
        lim = self.gain * self.f_max / self.dt
        spec["agents", "action"] = Bounded(
            -lim, lim, shape=leaf.shape, dtype=leaf.dtype, device=leaf.device
        )
        return spec


class ForceLimit(ConstraintBuilder):
    """``|F_k| <= f_max`` per axis, written in the shield's acceleration (4 linear rows)."""

    name = "force_limit"
    coupling = "agent"
    convex = True
    uses_eta = False  # a plain bound, not a barrier

    def __init__(self, f_max: float, c: float, gain: float):
        super().__init__()
        self.f_max, self.c, self.gain = f_max, c, gain
        self.register_buffer(
            "normals",
            torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=torch.float64),
        )

    def linearize(self, state: ShieldState) -> Rows:
        # +-(dt u_k + (1 - c) w_k) <= gain f_max   <=>   n . u <= (gain f_max - (1 - c) n . w) / dt
        n = self.normals.to(state.velocity)
        g = n.expand(*state.velocity.shape[:2], 4, 2)
        h = (self.gain * self.f_max - (1 - self.c) * state.velocity @ n.T) / state.dt
        return Rows(g=g, h=h, mask=torch.ones_like(h, dtype=torch.bool), coupling="agent")

    def margin(self, state: ShieldState, u: torch.Tensor) -> torch.Tensor:
        rows = self.linearize(state)
        return rows.h - (rows.g * u.unsqueeze(-2)).sum(-1)


def goal_seeking(td: TensorDictBase) -> TensorDictBase:
    """Nominal controller: fly z towards the goal at up to v_max (no collision avoidance)."""
    obs = td.get(("agents", "observation"))
    goal = obs[..., 0:2] - obs[..., 4:6]
    z, w = td.get(("agents", "position")), td.get(("agents", "velocity"))
    w_des = 1.0 * (goal - z)
    w_des = w_des * (v_max / w_des.norm(dim=-1, keepdim=True).clamp_min(v_max)).clamp(max=1.0)
    td.set(("agents", "action"), (w_des - w) / dt)
    return td


def make_env(shielded: bool) -> TransformedEnv:
    adapter = VmasDoubleIntegrator(p, q, c, gain, dt, f_max)
    if not shielded:
        return TransformedEnv(make_vmas(num_envs, SEED), adapter)
    shield = CBFShield(
        [CollisionBuilder(shield_radius), VelocityLimit(v_max), ForceLimit(f_max, c, gain)],
        dynamics=DoubleIntegrator(dt=dt, v_max=v_max, u_max=u_max),
        n_agents=N,
        mode="joint",
        backend="daqp",
        obstacle_key=None,
    )
    # inverse order: the shield filters u first, then the adapter turns it into a force
    return TransformedEnv(make_vmas(num_envs, SEED), Compose(adapter, shield))


def run(shielded: bool) -> dict[str, torch.Tensor]:
    env = make_env(shielded)
    check_env_specs(env)  # the transform's specs match what it writes
    with torch.no_grad():
        td = env.rollout(steps, goal_seeking, break_when_any_done=False)
    obs = td["next", "agents", "observation"]
    done = td["next", "done"].squeeze(-1)  # [B, T]: all agents on goal
    alive = ~torch.cat([torch.zeros_like(done[:, :1]), done[:, :-1]], 1).cumsum(1).bool()
    end = torch.where(done.any(1), done.int().argmax(1), steps - 1)  # each env's first episode
    gap = pair_min_distance(obs[..., 0:2])  # [B, T]
    hit = (gap < 2 * radius) & alive
    out = {
        "x0": td["agents", "observation"][:, 0, :, 0:2],
        "gap": torch.where(alive, gap, torch.inf),
        "collision_steps": hit.sum(1),  # [B]
        "arrived": done.any(1),
        "final_goal_distance": obs[torch.arange(num_envs), end, :, 4:6].norm(dim=-1).mean(-1),
        "positions": obs[..., 0:2],
        "end": end,
        "goal": obs[:, 0, :, 0:2] - obs[:, 0, :, 4:6],
    }
    if shielded:  # how well the fitted model predicted what VMAS did (no contact, no clamp)
        z, w = td["agents", "position"], td["agents", "velocity"]
        z1, w1 = td["next", "agents", "position"], td["next", "agents", "velocity"]
        u = td["next", "agents", "action_safe"]
        keep = alive[..., None, None]
        out["model_error_z"] = ((z1 - z - dt * w) * keep).abs().max()
        out["model_error_w"] = ((w1 - w - dt * u) * keep).abs().max()
        out["intervened"] = td["next", "agents", "shield_intervened"].float().mean()
        out["fallback"] = td["next", "shield_fallback"].float().mean()
    return out


plain, safe = run(shielded=False), run(shielded=True)
assert torch.equal(plain["x0"], safe["x0"]), "the two runs must start from the same states"
rows = [("without shield", plain), ("with shield", safe)]
print(f"\n{num_envs} episodes (seeds) x {steps} steps, 4 agents of radius {radius}:")
print(
    f"{'':16s} {'collision steps':>15s} {'episodes w/ coll.':>18s} {'min gap [m]':>12s} "
    f"{'all arrived':>12s} {'goal dist [m]':>14s}"
)
for name, r in rows:
    print(
        f"{name:16s} {int(r['collision_steps'].sum()):15d} "
        f"{(r['collision_steps'] > 0).float().mean().item():18.3f} "
        f"{r['gap'].min().item():12.4f} {r['arrived'].float().mean().item():12.3f} "
        f"{r['final_goal_distance'].mean().item():14.3f}"
    )
print(
    f"model error along the shielded rollout: z {safe['model_error_z'].item():.1e} m, "
    f"w {safe['model_error_w'].item():.1e} m/s"
)
print(
    f"shield: intervened on {safe['intervened'].item():.3f} of agent-steps, "
    f"fallback on {safe['fallback'].item():.3f} of env-steps"
)

# --- the claims ----------------------------------------------------------------------------------
assert plain["collision_steps"].sum() > 0, (
    "the nominal controller should collide without the shield"
)
assert safe["collision_steps"].sum() < plain["collision_steps"].sum(), (
    "the shield must reduce collisions"
)
if safe["model_error_z"] < 1e-5 and safe["model_error_w"] < 1e-5:
    # the fitted model held to float32 round-off: then the shield's guarantee applies exactly
    assert safe["collision_steps"].sum() == 0, "exact model, yet a collision: a shield bug"
print(
    f"collision steps: {int(plain['collision_steps'].sum())} -> {int(safe['collision_steps'].sum())}"
)

# --- picture: the closest approach per episode, with and without the shield ---------------------
show = int((plain["collision_steps"] > 0).nonzero()[0])  # an episode that collides unshielded
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 4))
for name, r in rows:
    ax0.hist(r["gap"].amin(1).numpy(), bins=30, alpha=0.6, label=name)
ax0.axvline(2 * radius, color="red", ls="--", label="contact (2 r)")
ax0.set_xlabel("closest distance between two agents in the episode [m]")
ax0.set_ylabel("episodes")
ax0.legend()
for i in range(N):
    for r, ls in ((plain, ":"), (safe, "-")):
        path = r["positions"][show, : int(r["end"][show]) + 1, i]  # its first episode
        ax1.plot(*path.T.numpy(), ls=ls, color=f"C{i}")
    ax1.scatter(*safe["x0"][show, i].numpy(), marker="x", color=f"C{i}")
    ax1.scatter(*safe["goal"][show, i].numpy(), marker="o", facecolors="none", color=f"C{i}")
ax1.set_aspect("equal")
ax1.set_title(f"episode {show}: dotted without, solid with the shield", fontsize=10)
fig.tight_layout()
fig.savefig(out / "vmas_navigation_shield.png", dpi=100)
print(f"wrote {out / 'vmas_navigation_shield.png'}")
