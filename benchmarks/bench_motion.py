"""What the assignment rules' motion terms do behind the shield: coverage, steps and speed.

Each hand-made assignment rule (greedy and Hungarian, cohesion 10) runs with straight
headings and with each motion term (`centroid_pull`, `consensus`,
`safe_coverage.policies.assignment.MOTION_TERMS`) at the given weight, and the shipped
`cem` rule as it is; every row on the same episodes (one batched env per row, the seed's
layouts), behind the Table I shield, one episode per env (no auto-reset). Reported per
scenario and row: coverage and steps (mean, 95 % half-width), the change in coverage
against the same rule with straight headings on the same episodes (paired), the mean
speed over the episode's steps as a fraction of `v_max` (what the shield's braking
costs), the mean shield correction and the share of episodes connected and
collision-free.

    OMP_NUM_THREADS=1 python benchmarks/bench_motion.py --scenarios a b c d --episodes 100 --seed 777
"""

from __future__ import annotations

import argparse
import sys

import torch
from _results import write_results
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.evaluation.metrics import aggregate, episode_metrics
from safe_coverage.experiments import shipped_checkpoint
from safe_coverage.policies import make_controller
from safe_coverage.policies.factory import controller_shield
from safe_coverage.shield import CBFShield
from safe_coverage.training import load_trained


def rollout(scenario: str, policy, episodes: int, seed: int) -> dict[str, torch.Tensor]:
    """Per-episode coverage, steps, mean speed / v_max, mean correction, safety `[E]`."""
    cfg = make_config(scenario)
    base = CoverageEnv(cfg, num_envs=episodes, seed=seed)
    env = TransformedEnv(base, CBFShield.for_env(base, **controller_shield()))
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ro = env.rollout(cfg.max_steps, policy, auto_reset=False, tensordict=env.reset(),
                         break_when_any_done=False)
    m = episode_metrics(ro, cfg.coverage_target)
    steps = m["steps"].long()
    live = (torch.arange(cfg.max_steps).unsqueeze(0) < steps.unsqueeze(1)).double()  # [E, T]
    speed = ro["next", "agents", "velocity"].norm(dim=-1).double().mean(-1) / cfg.v_max
    corr = ro["next", "agents", "shield_correction"].squeeze(-1).double().mean(-1)
    per = live.sum(1).clamp_min(1)
    return {"coverage": m["coverage_rate"].double(), "steps": m["steps"].double(),
            "speed": (speed * live).sum(1) / per, "correction": (corr * live).sum(1) / per,
            "safe": (m["connectivity_episode"].bool() & (m["collision_episode"] == 0)).double()}


def mean_ci(x: torch.Tensor) -> tuple[float, float | None]:
    """`(mean, 95 % half-width)` of per-episode values (`aggregate`'s)."""
    agg = aggregate({"x": x})["x"]
    return agg["mean"], agg["ci95"]


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["a", "b", "c", "d"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--consensus", type=float, default=5.0, help="weight of `consensus`")
    p.add_argument("--centroid-pull", type=float, default=2.0, help="weight of `centroid_pull`")
    p.add_argument("--out", default="benchmarks/results/bench_motion.json")
    args = p.parse_args()
    torch.set_num_threads(1)
    variants = {"straight": {}, f"centroid_pull {args.centroid_pull:g}":
                {"centroid_pull": args.centroid_pull},
                f"consensus {args.consensus:g}": {"consensus": args.consensus}}
    rows = []
    print("| scenario | rule | motion | coverage | paired change | steps | speed / v_max "
          "| correction | safe episodes |")
    print("|---|---|---|---|---|---|---|---|---|")
    for sc in args.scenarios:
        cfg = make_config(sc)
        runs = [(rule, name, make_controller(rule, cfg, cohesion=10.0, **opts))
                for rule in ("greedy", "hungarian") for name, opts in variants.items()]
        runs.append(("cem", "shipped", load_trained(shipped_checkpoint("cem", sc)).policy))
        straight = {}
        for rule, name, policy in runs:
            r = rollout(sc, policy, args.episodes, args.seed)
            if name == "straight":
                straight[rule] = r["coverage"]
            diff = mean_ci(r["coverage"] - straight[rule]) if rule in straight else None
            row = {"scenario": sc, "rule": rule, "motion": name,
                   **{k: mean_ci(v) for k, v in r.items()},
                   "coverage_change": diff}
            rows.append(row)
            change = "" if diff is None or name == "straight" else f"{diff[0]:+.4f} ± {diff[1]:.4f}"
            print(f"| ({sc}) | {rule} | {name} | {row['coverage'][0]:.3f} ± {row['coverage'][1]:.3f} "
                  f"| {change} | {row['steps'][0]:.1f} | {row['speed'][0]:.3f} "
                  f"| {row['correction'][0]:.3f} | {row['safe'][0]:.2f} |", flush=True)
    write_results(args.out, "bench_motion.py", sys.argv[1:], rows, episodes=args.episodes,
                  seed=args.seed)


if __name__ == "__main__":
    main()
