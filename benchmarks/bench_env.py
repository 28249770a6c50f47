"""Env-steps/s of CoverageEnv vs TorchRL's VmasEnv("discovery"), side by side.

Run:
    python benchmarks/bench_env.py                      # 1, 64, 1024, 4096 envs
    python benchmarks/bench_env.py --num-envs 1024 --repeats 7

Both envs are stepped with a fixed random action through ``env.step`` + ``step_mdp``
(the same TorchRL path a collector uses), interleaved per repeat so machine noise hits
both alike. Reports the median over repeats and the ratio; writes JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from torchrl.envs.utils import step_mdp

from safe_coverage.envs import CoverageEnv


def make_vmas(num_envs: int, device: str):
    try:
        from torchrl.envs.libs.vmas import VmasEnv
    except Exception as exc:  # pragma: no cover - optional
        return None, f"torchrl VmasEnv unavailable: {exc}"
    try:
        env = VmasEnv("discovery", num_envs=num_envs, n_agents=4, n_targets=20, device=device,
                      continuous_actions=True)
    except Exception as exc:  # vmas not installed
        return None, f"vmas unavailable ({type(exc).__name__}: {exc}); pip install 'safe-coverage[vmas]'"
    return env, ""


def steps_per_second(env, n_steps: int) -> float:
    td = env.reset()
    action = env.full_action_spec.rand()
    td.update(action)
    for _ in range(3):  # warm-up
        td = step_mdp(env.step(td)).update(action)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        td = step_mdp(env.step(td)).update(action)
    return env.batch_size.numel() * n_steps / (time.perf_counter() - t0)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--steps", type=int, default=30, help="steps per timing")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--device", default="cpu")
    p.add_argument("--no-vmas", action="store_true")
    p.add_argument("--out", default="benchmarks/results/bench_env.json")
    args = p.parse_args(argv)
    rows, note = [], ""
    for n in args.num_envs:
        ours = CoverageEnv(num_envs=n, device=args.device, seed=0)
        vmas, note_n = ((None, "VMAS columns skipped (--no-vmas)") if args.no_vmas
                         else make_vmas(n, args.device))
        note = note or note_n
        r_ours, r_vmas = [], []
        for _ in range(args.repeats):
            r_ours.append(steps_per_second(ours, args.steps))
            if vmas is not None:
                r_vmas.append(steps_per_second(vmas, max(3, args.steps // 3)))
        row = {
            "num_envs": n,
            "coverage_env_steps_per_s": statistics.median(r_ours),
            "vmas_discovery_steps_per_s": statistics.median(r_vmas) if r_vmas else None,
        }
        row["ratio"] = (row["coverage_env_steps_per_s"] / row["vmas_discovery_steps_per_s"]
                        if r_vmas else None)
        rows.append(row)
        if vmas is not None:
            vmas.close()
    print(f"{'num_envs':>9} {'CoverageEnv steps/s':>20} {'VMAS discovery steps/s':>23} {'ratio':>7}")
    for r in rows:
        v = f"{r['vmas_discovery_steps_per_s']:>23,.0f}" if r["vmas_discovery_steps_per_s"] else f"{'-':>23}"
        ratio = f"{r['ratio']:>6.1f}x" if r["ratio"] else f"{'-':>7}"
        print(f"{r['num_envs']:>9} {r['coverage_env_steps_per_s']:>20,.0f} {v} {ratio}")
    if note:
        print("note:", note)
    result = {
        "benchmark": "env_steps_per_second",
        "device": args.device,
        "torch_threads": torch.get_num_threads(),
        "machine": platform.platform(),
        "repeats": args.repeats,
        "steps": args.steps,
        "rows": rows,
        "note": note,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
