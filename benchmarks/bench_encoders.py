"""Cost of the actor encoders: one DAgger update step and one acting forward pass.

Run (one torch thread):
    OMP_NUM_THREADS=1 python benchmarks/bench_encoders.py
    OMP_NUM_THREADS=1 python benchmarks/bench_encoders.py --batch 256 --pois 20 40 --repeats 200

For every `TrainConfig.actor_encoder` and PoI count M it builds the DAgger learner of
the `dagger` preset (shared parameters, `hidden` 256, `depth` 2, velocity output,
relative observations with the agent id) on scenario (a) with M PoIs, fills a batch of
`--batch` x N observations from real env steps, and times

- `update`: one step of `ImitationLoss` (forward, backward, Adam) on that batch,
- `act`: the deterministic policy's forward pass on one `--act-envs` env batch.

Prints a Markdown table (medians of `--repeats` timings after warm-up: this thread's
CPU time, the one to compare on a shared machine, and wall-clock) and writes JSON
(`--out`).
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from safe_coverage.algorithms.dagger import EXPERT_VCMD, ImitationLoss
from safe_coverage.algorithms.encoders import ACTOR_ENCODERS
from safe_coverage.algorithms.maddpg import make_actor, make_actor_net
from safe_coverage.envs import CoverageEnv
from safe_coverage.training import load_config


def _timed(fn, repeats: int, warmup: int = 10) -> tuple[float, float]:
    """Median wall-clock and median CPU time (this thread) of `fn` [ms]; on a shared
    machine the CPU time is the one to compare (it leaves out waiting for a core)."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return 1e3 * statistics.median(wall), 1e3 * statistics.median(cpu)


def measure(encoder: str, n_pois: int, batch: int, act_envs: int, repeats: int) -> dict:
    cfg = load_config("dagger", {"actor_encoder": encoder, "env_overrides": {"n_pois": n_pois}})
    env = CoverageEnv(num_envs=batch, seed=0, **{**cfg.env_overrides})
    torch.manual_seed(0)
    net = make_actor_net(env, cfg)
    learner = make_actor(env, cfg, net)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):  # a few random steps: some PoIs covered
        td["agents", "action"] = (torch.rand(td["agents", "position"].shape, generator=gen) - 0.5) * 4
        td = env.step(td)["next"]
    n = env.config.n_agents
    data = TensorDict({("agents", "observation"): td["agents", "observation"],
                       ("agents", "velocity"): td["agents", "velocity"],
                       EXPERT_VCMD: torch.rand(batch, n, 2, generator=gen) * 2 - 1},
                      batch_size=[batch])
    loss = ImitationLoss(learner, env.config.v_max)
    opt = torch.optim.Adam(learner.parameters(), lr=1e-3)

    def update() -> None:
        opt.zero_grad()
        loss(data)["loss_imitation"].backward()
        opt.step()

    act_td = data[:act_envs].clone()

    def act() -> None:
        with torch.no_grad():
            learner(act_td.clone(False))

    (update_wall, update_cpu), (act_wall, act_cpu) = _timed(update, repeats), _timed(act, repeats)
    return {"encoder": encoder, "n_pois": n_pois, "batch": batch, "n_agents": n,
            "obs_dim": int(data["agents", "observation"].shape[-1]),
            "params": sum(p.numel() for p in learner.parameters()),
            "update_wall_ms": update_wall, "update_cpu_ms": update_cpu,
            "act_wall_ms": act_wall, "act_cpu_ms": act_cpu}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--pois", type=int, nargs="+", default=[20, 40])
    ap.add_argument("--act-envs", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--out", default="benchmarks/results/encoders.json")
    args = ap.parse_args()
    rows = [measure(e, m, args.batch, args.act_envs, args.repeats)
            for m in args.pois for e in ACTOR_ENCODERS]
    print(f"| encoder | M | obs dim | params | update ({args.batch} x N) CPU / wall [ms] | "
          f"act ({args.act_envs} envs) CPU / wall [ms] |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['encoder']} | {r['n_pois']} | {r['obs_dim']} | {r['params']} | "
              f"{r['update_cpu_ms']:.2f} / {r['update_wall_ms']:.2f} | "
              f"{r['act_cpu_ms']:.2f} / {r['act_wall_ms']:.2f} |")
    meta = {"torch": torch.__version__, "threads": torch.get_num_threads(),
            "machine": platform.processor() or platform.machine()}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
