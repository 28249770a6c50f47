"""What the shield's one-step pair cut costs in coverage against the exact cut.

`CBFShield(pairs="exact")` keeps every collision and obstacle row an admissible action
can make active (the same safe action as the dense rows); `pairs="one_step"` keeps only
the pairs one step can bring into contact (safe, the QP's answer may change; docs/shield.md
"Which pairs the shield keeps"). This script runs the shielded greedy rule (decentralized,
spanning-tree edges) on a swarm scenario with each cut, the same seeds, and prints
coverage, steps, the shield's intervention and fallback rates and the wall-clock.

    OMP_NUM_THREADS=1 python benchmarks/bench_pair_cut.py --scenario swarm64 --envs 4 --seeds 777 5555
"""

from __future__ import annotations

import argparse
import sys
import time

import torch
from _results import write_results
from torchrl.envs import TransformedEnv

from safe_coverage import CBFShield, CoverageEnv
from safe_coverage.envs import make_config
from safe_coverage.evaluation import aggregate, run_episodes
from safe_coverage.policies import make_controller

COLUMNS = ("coverage_rate", "steps", "connectivity_episode", "collision_episode",
           "shield_intervention_rate", "shield_fallback_rate")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenario", default="swarm64", help="a swarm scenario (swarm16, swarm64, ...)")
    p.add_argument("--envs", type=int, default=4, help="episodes per seed, as one batched env")
    p.add_argument("--seeds", type=int, nargs="+", default=[777, 5555])
    p.add_argument("--out", default="benchmarks/results/bench_pair_cut.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    cfg = make_config(args.scenario)
    rows = []
    print(f"{'pairs':9s} {'seed':>5s} " + " ".join(f"{c[:12]:>12s}" for c in COLUMNS) + "   wall s")
    for seed in args.seeds:
        for pairs in ("exact", "one_step"):
            env = CoverageEnv(cfg, num_envs=args.envs, seed=seed)
            env = TransformedEnv(env, CBFShield.for_env(env, mode="decentralized",
                                                        connectivity_edges="mst", pairs=pairs))
            t0 = time.perf_counter()
            agg = aggregate(run_episodes(env, make_controller("greedy", cfg))[0])
            row = {"scenario": args.scenario, "pairs": pairs, "seed": seed, "episodes": args.envs,
                   **{c: agg[c]["mean"] for c in COLUMNS}, "wall_s": time.perf_counter() - t0}
            rows.append(row)
            print(f"{pairs:9s} {seed:5d} " + " ".join(f"{row[c]:12.4g}" for c in COLUMNS)
                  + f"   {row['wall_s']:.1f}", flush=True)
    write_results(args.out, "bench_pair_cut.py", sys.argv[1:] if argv is None else argv, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
