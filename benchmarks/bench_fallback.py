"""Fallback rate of the default shield under random nominal actions.

Scenario (a), `CBFShield.for_env` defaults (conservative connectivity rows), random
actions drawn from the env's action spec; reports the fraction of env-steps whose
`shield_fallback` is set, per mode and seed, as JSON and a Markdown table.

    python benchmarks/bench_fallback.py --envs 64 --steps 100 --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield


def measure(mode: str, envs: int, steps: int, seed: int) -> dict:
    base = CoverageEnv(scenario="a", num_envs=envs, seed=seed, max_steps=10**6)
    env = TransformedEnv(base, CBFShield.for_env(base, mode=mode))
    torch.manual_seed(seed)
    t = time.perf_counter()
    td = env.rollout(steps, break_when_any_done=False)
    fb = td["next", "shield_fallback"].float().mean().item()
    return dict(mode=mode, seed=seed, env_steps=td.numel(), fallback=fb,
                wall_s=time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", type=int, default=64)
    p.add_argument("--steps", type=int, default=100)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--modes", nargs="+", default=["joint", "decentralized"])
    p.add_argument("--out", default="benchmarks/results/bench_fallback.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = [measure(m, a.envs, a.steps, s) for m in a.modes for s in a.seeds]
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(dict(args=vars(a), rows=rows), indent=2) + "\n")
    print("| mode | seed | env-steps | fallback |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['mode']} | {r['seed']} | {r['env_steps']} | {100 * r['fallback']:.3f} % |")


if __name__ == "__main__":
    main()
