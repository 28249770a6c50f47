"""The shield's QP time budget on a degenerate workload: per-step wall time and fallback.

The workload: the decentralized shield on scenario (c), every UAV flying at its nearest
obstacle at 2.5 u_max. Agents end up pinned between an obstacle and their neighbours,
where the per-agent QP's feasible set around the stop action is a sliver; ProxQP
(`proxqp`, `proxqp-batch`) runs such problems into its iteration caps (about a second each
on a loaded CPU), so steps slow down as more agents get pinned. For each backend and
`CBFShield(time_limit_s=...)` it reports the total and slowest step time, the fallback
rate and the violations of the true state (collision, obstacle, disconnected env-steps).
A run stops early once `--max-wall` seconds are spent (its steps done are reported).

    python benchmarks/bench_qp_budget.py --envs 128 --steps 80 --backends proxqp-batch daqp \
        --time-limits none 1.0 --max-wall 300 --out benchmarks/results/bench_qp_budget.json
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield


def toward_nearest_obstacle(td, u_max: float):
    """Every UAV accelerates at `2.5 u_max` towards its nearest obstacle centre."""
    x, o = td["agents", "position"], td["obstacle_position"]
    e = o.unsqueeze(-3) - x.unsqueeze(-2)  # [B, N, K, 2]
    k = e.norm(dim=-1).argmin(-1)
    to = torch.gather(e, -2, k[..., None, None].expand(*k.shape, 1, 2)).squeeze(-2)
    td["agents", "action"] = 2.5 * u_max * to / to.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return td


def violations(td, cfg) -> dict[str, int]:
    """Env-steps with a collision, an obstacle hit or a disconnected team (true state, numpy-free)."""
    x = td["next", "agents", "position"].to(torch.float64)
    d = (x.unsqueeze(-2) - x.unsqueeze(-3)).norm(dim=-1)
    n = d.shape[-1]
    d = d + torch.eye(n, dtype=d.dtype) * 1e9
    o = td["next", "obstacle_position"].to(torch.float64)
    do = (x.unsqueeze(-2) - o.unsqueeze(-3)).norm(dim=-1)
    adj = (d <= cfg.comm_radius).to(torch.float64)
    reach = torch.eye(n, dtype=torch.float64).expand_as(adj).clone()
    for _ in range(n):
        reach = ((reach + reach @ adj) > 0).to(torch.float64)
    return dict(
        collision=int((d.amin((-1, -2)) < 2 * cfg.uav_radius).sum()),
        obstacle=int((do.flatten(-2).amin(-1) < cfg.obstacle_safe_distance).sum()),
        disconnected=int((reach.amin((-1, -2)) == 0).sum()),
    )


def run(backend: str, limit: float | None, envs: int, steps: int, seed: int, max_wall: float):
    base = CoverageEnv(scenario="c", num_envs=envs, seed=seed, max_steps=10**6)
    shield = CBFShield.for_env(base, mode="decentralized", backend=backend, time_limit_s=limit)
    env = TransformedEnv(base, shield)
    u_max = base.config.u_max
    td = env.reset()
    step_times, fallback, bad = [], [], dict(collision=0, obstacle=0, disconnected=0)
    finite = True
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(steps):
            t = time.perf_counter()
            td = env.step(toward_nearest_obstacle(td, u_max))
            step_times.append(time.perf_counter() - t)
            fallback.append(float(td["next", "shield_fallback"].float().mean()))
            finite &= bool(torch.isfinite(td["next", "agents", "action_safe"]).all())
            for k, v in violations(td, base.config).items():
                bad[k] += v
            td = step_mdp(td)
            if time.perf_counter() - t0 > max_wall:
                break
    return {
        "backend": backend,
        "time_limit_s": limit,
        "envs": envs,
        "steps_requested": steps,
        "steps_done": len(step_times),
        "total_s": sum(step_times),
        "slowest_step_s": max(step_times),
        "fallback_rate": sum(fallback) / len(fallback),
        "violations": bad,
        "finite": finite,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=128)
    parser.add_argument("--steps", type=int, default=80)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--backends", nargs="+", default=["proxqp-batch", "daqp"])
    parser.add_argument("--time-limits", nargs="+", default=["none", "1.0"],
                        help="CBFShield(time_limit_s=...) values; 'none' for no budget")
    parser.add_argument("--max-wall", type=float, default=300.0,
                        help="stop a run after this many seconds (steps done are reported)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    rows = []
    for backend in args.backends:
        for raw in args.time_limits:
            limit = None if raw.lower() == "none" else float(raw)
            row = run(backend, limit, args.envs, args.steps, args.seed, args.max_wall)
            rows.append(row)
            print(
                f"{backend:<13} time_limit_s={limit!s:<5} steps {row['steps_done']:>3}/{args.steps}"
                f"  total {row['total_s']:7.1f} s  slowest step {row['slowest_step_s']:6.2f} s"
                f"  fallback {row['fallback_rate']:.4f}  violations {row['violations']}"
                f"  finite {row['finite']}",
                flush=True,
            )
    if args.out:
        meta = {"torch": torch.__version__, "python": platform.python_version(),
                "threads": args.threads, "command_args": vars(args) | {"out": str(args.out)}}
        args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")


if __name__ == "__main__":
    main()
