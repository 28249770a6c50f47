"""Cost and coverage of the lookahead planner's settings against the reactive rules.

Every controller runs behind the Table I shield (`controller_shield`) on the same
batched episodes (one env per episode, same seed, so the same layouts), interleaved
`--repeats` times in one process; coverage and steps are deterministic, the wall-clock
per episode is the median over the repeats. `sim steps / step` is what a setting
simulates per real env-step: `R * H / replan_every` for the planner (`R` = 9 rules),
0 for a reactive rule.

    OMP_NUM_THREADS=1 python benchmarks/bench_planner.py --scenarios a b c d --episodes 32 --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch
from _results import write_results
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.evaluation.metrics import aggregate, run_episodes
from safe_coverage.experiments.table import controller_shield
from safe_coverage.policies import make_controller
from safe_coverage.policies.lookahead import EPISODE, default_candidates
from safe_coverage.shield import CBFShield

SETTINGS: dict[str, tuple[str, dict]] = {
    "greedy (cohesion 10)": ("greedy", {}),
    "hungarian (cohesion 10)": ("hungarian", {}),
    "lookahead H=40, every 4 (default)": ("lookahead", {"horizon": 40, "replan_every": 4}),
    "lookahead H=episode, every 20": ("lookahead", {"horizon": EPISODE, "replan_every": 20}),
    "lookahead H=episode, once": ("lookahead", {"horizon": EPISODE, "replan_every": None}),
}


def resolve(label: str, T: int) -> tuple[str, dict]:
    """The controller name and its options (`replan_every=None`: once, at step 0)."""
    name, opts = SETTINGS[label]
    if name == "lookahead" and opts["replan_every"] is None:
        opts = {**opts, "replan_every": T}
    return name, opts


def sim_steps_per_step(name: str, opts: dict, T: int, R: int) -> float:
    """Simulated env-steps per real env-step (the planner's extra cost)."""
    if name != "lookahead":
        return 0.0
    every = opts["replan_every"]
    plans = range(0, T, every)
    H = [T - t if opts["horizon"] == EPISODE else opts["horizon"] for t in plans]
    return R * sum(H) / T


def run(scenario: str, label: str, episodes: int, seed: int) -> tuple[dict, float]:
    cfg = make_config(scenario)
    name, opts = resolve(label, cfg.max_steps)
    base = CoverageEnv(cfg, num_envs=episodes, seed=seed)
    env = TransformedEnv(base, CBFShield.for_env(base, **controller_shield()))
    policy = make_controller(name, cfg, shield_options=controller_shield(), **opts)
    t0 = time.perf_counter()
    metrics, _ = run_episodes(env, policy)
    return aggregate(metrics), (time.perf_counter() - t0) / episodes


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["a", "b", "c", "d"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--out", default="benchmarks/results/bench_planner.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    print("| scenario | controller | coverage | steps | sim steps / step | s / episode (median) | x reactive greedy |")
    print("|---|---|---|---|---|---|---|")
    for sc in a.scenarios:
        T = make_config(sc).max_steps
        R = len(default_candidates(make_config(sc)))
        walls: dict[str, list[float]] = {s: [] for s in a.settings}
        aggs: dict[str, dict] = {}
        for _ in range(a.repeats):  # interleaved: every setting once per repeat
            for label in a.settings:
                aggs[label], w = run(sc, label, a.episodes, a.seed)
                walls[label].append(w)
        ref = statistics.median(walls[a.settings[0]])
        for label in a.settings:
            name, opts = resolve(label, T)
            med = statistics.median(walls[label])
            row = dict(scenario=sc, controller=label, coverage=aggs[label]["coverage_rate"]["mean"],
                       steps=aggs[label]["steps"]["mean"],
                       connected=aggs[label]["connectivity_episode"]["mean"],
                       collision=aggs[label]["collision_episode"]["mean"],
                       sim_steps_per_step=sim_steps_per_step(name, opts, T, R),
                       wall_s_per_episode=walls[label], wall_s_per_episode_median=med,
                       ratio_to_first=med / ref)
            rows.append(row)
            print(f"| ({sc}) | {label} | {row['coverage']:.3f} | {row['steps']:.1f} | "
                  f"{row['sim_steps_per_step']:.1f} | {med:.3f} | {med / ref:.1f} |", flush=True)
    write_results(a.out, "bench_planner.py", sys.argv[1:], rows, episodes=a.episodes,
                  seed=a.seed, repeats=a.repeats,
                  shield=controller_shield())


if __name__ == "__main__":
    main()
