"""Violations under a bounded model error, with and without the shield's robust margins.

`PerturbedCoverageEnv` (scenario (a)) adds position noise of radius `dp` and velocity
noise of radius `dv = dp` [m/s] per agent and step (uniform in the disc); the shield is
`CBFShield.for_env` without a disturbance ("plain") or with
`Disturbance(**env.disturbance_bound())` ("robust"). Nominals: the greedy coverage
controller (`make_controller("greedy", ...)`), uniform random actions, and two
adversarial ones (every UAV at full thrust away from the team's centre, "disperse", or
at its nearest neighbour, "converge"). Violations are judged on the env's true state:
env-steps with two UAVs closer than `2 R_m`, a UAV within `R_o` of an obstacle, or a
disconnected team (`||x_i - x_j|| <= R_c` graph). Coverage is the fraction of PoIs
covered at the end of each 80-step episode (greedy only; the others do not cover).

    python benchmarks/bench_robust.py --envs 16 --steps 80
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs.perturbed import PerturbedCoverageEnv
from safe_coverage.policies import make_controller
from safe_coverage.shield import CBFShield, Disturbance


def _adversarial(kind: str, u_max: float):
    def policy(td):
        x = td["agents", "position"]
        if kind == "disperse":
            d = x - x.mean(-2, keepdim=True)
        else:  # converge: at the nearest neighbour
            diff = x.unsqueeze(2) - x.unsqueeze(1)
            d2 = diff.square().sum(-1) + torch.eye(x.shape[-2], dtype=x.dtype) * 1e12
            j = d2.argmin(-1)
            d = torch.gather(x, 1, j.unsqueeze(-1).expand_as(x)) - x
        td["agents", "action"] = 2.5 * u_max * d / d.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return td

    return policy


def _policy(name: str, env):
    cfg = env.base_env.config
    if name == "random":
        return None  # the env's random actions
    if name in ("disperse", "converge"):
        return _adversarial(name, cfg.u_max)
    return make_controller(name, cfg)


def _violations(td, cfg) -> dict[str, float]:
    x = td["next", "agents", "position"]  # [B, T, N, 2]
    d = torch.cdist(x, x) + torch.eye(x.shape[-2], dtype=x.dtype) * 1e9
    obs = td["next", "obstacle_position"]
    coll = d.amin((-1, -2)) < 2 * cfg.uav_radius
    hit = torch.zeros_like(coll)
    if obs.shape[-2]:
        hit = torch.cdist(x, obs).amin((-1, -2)) < cfg.obstacle_safe_distance
    adj = (torch.cdist(x, x) <= cfg.comm_radius).to(torch.float32)
    reach = adj
    for _ in range(x.shape[-2]):
        reach = (reach @ adj).clamp_max(1.0)
    disc = ~(reach[..., 0, :] > 0).all(-1)
    return dict(collision=coll.double().mean().item(), obstacle=hit.double().mean().item(),
                disconnected=disc.double().mean().item(),
                any=(coll | hit | disc).double().mean().item())


def measure(mode: str, nominal: str, dp: float, robust: bool, envs: int, steps: int,
            seed: int) -> dict:
    base = PerturbedCoverageEnv(scenario="a", num_envs=envs, seed=seed, max_steps=steps,
                                position_noise=dp, velocity_noise=dp)
    dist = Disturbance(**base.disturbance_bound()) if robust else None
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode, disturbance=dist))
    cfg = base.config
    torch.manual_seed(seed)
    t = time.perf_counter()
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the plain shield's unsafe states
        td = env.rollout(steps, _policy(nominal, env), break_when_any_done=False)
    wall = time.perf_counter() - t
    covered = (td["next", "poi_coverage"] >= cfg.coverage_target).double().mean(-1)  # [B, T]
    row = dict(mode=mode, nominal=nominal, dp=dp, dv=dp, robust=robust, env_steps=td.numel(),
               coverage=covered.amax(-1).mean().item(),
               fallback=td["next", "shield_fallback"].double().mean().item(), wall_s=wall)
    row.update(_violations(td, cfg))
    return row


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--steps", type=int, default=80)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dp", type=float, nargs="+", default=[0.0, 0.005, 0.01, 0.02])
    p.add_argument("--modes", nargs="+", default=["joint", "decentralized"])
    p.add_argument("--nominals", nargs="+", default=["greedy", "random", "disperse", "converge"])
    p.add_argument("--out", default="benchmarks/results/bench_robust.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    print("| mode | nominal | dp = dv | margins | collision | obstacle | disconnected | "
          "coverage | fallback | s |\n|---|---|---:|---|---:|---:|---:|---:|---:|---:|", flush=True)
    for mode in a.modes:
        for nominal in a.nominals:
            for dp in a.dp:
                for robust in ((False,) if dp == 0 else (False, True)):
                    r = measure(mode, nominal, dp, robust, a.envs, a.steps, a.seed)
                    rows.append(r)
                    cov = f"{r['coverage']:.3f}" if nominal == "greedy" else "-"
                    print(f"| {mode} | {nominal} | {dp:g} | {'robust' if robust else 'plain'} | "
                          f"{100 * r['collision']:.2f} % | {100 * r['obstacle']:.2f} % | "
                          f"{100 * r['disconnected']:.2f} % | {cov} | {100 * r['fallback']:.2f} % | "
                          f"{r['wall_s']:.1f} |", flush=True)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(args=vars(a), rows=rows), indent=2) + "\n")


if __name__ == "__main__":
    main()
