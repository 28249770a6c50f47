"""Latency of one control step for one env: what a deployed team waits for each step.

Table I's `wall_s_per_episode` is a batch's wall-clock time divided by its episodes (100
episodes as one batched env): the throughput of evaluation. A deployed team runs one
env, and each step waits for the controller, the shield and the env's step. This script
steps one env (`num_envs=1`) through whole episodes and times every step: the policy (or
controller, the planner's simulations included), the shield's QP and the env. Each
setting runs `--episodes` episodes (seeds `--seed`, `--seed + 1`, ...), interleaved with
the other settings `--repeats` times in one process; the table gives the median step,
the 95th percentile and the slowest step over all of them (the planner's re-plan steps
are its slowest), in milliseconds.

    OMP_NUM_THREADS=1 python benchmarks/bench_latency.py --scenarios a b c d --episodes 2 --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _results import write_results
from torchrl.envs import TransformedEnv

from safe_coverage import CBFShield, CoverageEnv
from safe_coverage.envs import make_config
from safe_coverage.experiments import shipped_checkpoint
from safe_coverage.policies.factory import controller_for, controller_shield
from safe_coverage.training import load_trained

PLANNER_OVER_CEM = {"horizon": "episode", "replan_every": 20,
                    "candidates": ["cem", {"hungarian": {"cohesion": 0.0}},
                                   {"hungarian": {"cohesion": 5.0}}]}
"""The results page's planner over the learned rule (three candidates, re-plans every 20)."""

SETTINGS: dict[str, tuple[str, dict]] = {
    "marlsp (shipped)": ("marlsp", {}),
    "cem (shipped)": ("cem", {}),
    "greedy+shield": ("greedy", {}),
    "planner over cem": ("lookahead", PLANNER_OVER_CEM),
}


def make_setting(kind: str, options: dict, scenario: str, seed: int):
    """`(env with one episode, policy)`: a shipped checkpoint in its own training env, or
    a controller behind the Table I shield (`controller_shield`)."""
    if kind in ("marlsp", "cem"):
        trained = load_trained(shipped_checkpoint(kind, scenario))
        return trained.make_env(num_envs=1, seed=seed), trained.policy
    cfg = make_config(scenario)
    base = CoverageEnv(cfg, num_envs=1, seed=seed)
    env = TransformedEnv(base, CBFShield.for_env(base, **controller_shield()))
    policy = controller_for(kind, cfg, scenario, controller_shield(), {kind: options})
    return env, policy


def step_times(env, policy) -> list[float]:
    """Seconds of every step of one episode (policy, shield, env), the env's horizon T."""
    from tensordict.nn import set_interaction_type
    from torchrl.envs.utils import ExplorationType, step_mdp

    times = []
    with torch.no_grad(), set_interaction_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        for _ in range(env.base_env.config.max_steps):
            t0 = time.perf_counter()
            td = env.step(policy(td))
            times.append(time.perf_counter() - t0)
            td = step_mdp(td)
    return times


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenarios", nargs="+", default=["a"])
    ap.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=777)
    ap.add_argument("--out", default="benchmarks/results/latency.json")
    args = ap.parse_args(argv)
    if args.episodes < 1 or args.repeats < 1:
        ap.error("--episodes and --repeats must be >= 1")
    rows = []
    for scenario in args.scenarios:
        made = {name: [make_setting(*SETTINGS[name], scenario, args.seed + e)
                       for e in range(args.episodes)] for name in args.settings}
        times: dict[str, list[float]] = {name: [] for name in args.settings}
        for _ in range(args.repeats):  # interleaved: the machine's load hits every setting
            for name in args.settings:
                for env, policy in made[name]:
                    times[name] += step_times(env, policy)
        base = statistics.median(times[args.settings[0]])
        for name in args.settings:
            t = sorted(times[name])
            med = statistics.median(t)
            rows.append({"scenario": scenario, "setting": name, "steps": len(t),
                         "median_ms": 1e3 * med, "p95_ms": 1e3 * t[int(0.95 * (len(t) - 1))],
                         "max_ms": 1e3 * t[-1], "median_vs_first": med / base})
    print(f"{'scenario':<9}{'setting':<22}{'median ms':>10}{'p95 ms':>9}{'max ms':>9}"
          f"{'x first':>9}")
    for r in rows:
        print(f"{r['scenario']:<9}{r['setting']:<22}{r['median_ms']:>10.2f}{r['p95_ms']:>9.2f}"
              f"{r['max_ms']:>9.1f}{r['median_vs_first']:>9.2f}")
    write_results(args.out, "bench_latency.py", argv if argv is not None else sys.argv[1:],
                  rows, episodes=args.episodes, repeats=args.repeats, seed=args.seed,
                  num_envs=1)


if __name__ == "__main__":
    main()
