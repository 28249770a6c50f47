"""How much of the area a shielded team can reach: a scripted line sweep per edge rule.

Run:
    python benchmarks/bench_formation.py                       # scenario a, 64 episodes
    python benchmarks/bench_formation.py --scenario lab --spacing 4 5

A scripted controller (no learning) flies the four UAVs from the spawn pack into a line
``spacing`` metres apart along x near the bottom of the area, then sweeps it to the top:
each UAV tracks its waypoint with ``v_cmd = 2 (target - x)``
(:func:`~safe_coverage.envs.model.velocity_tracking_acceleration`). The same controller
runs unshielded and through the joint :class:`~safe_coverage.shield.CBFShield` with each
``connectivity_edges`` rule. The line keeps every neighbour within ``R_c``, so the plan is
safe; what differs is whether the shield lets the team *get* there. With the paper's
critical edges (Definition 1) two UAVs leaving for opposite sides keep their edge while no
third UAV is near both, and the team locks half way. The table shows coverage, completion
and the team's final spread (largest pairwise distance) per rule.

Writes ``benchmarks/results/bench_formation.json``.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.envs.model import velocity_tracking_acceleration
from safe_coverage.shield import CBFShield

RULES = ("none", "critical", "mst", "all")


def sweep(scenario: str, rule: str, spacing: float, episodes: int, seed: int, backend: str) -> dict:
    cfg = make_config(scenario)
    n, side = cfg.n_agents, cfg.area_size
    base = CoverageEnv(cfg, num_envs=episodes, seed=seed, dtype=torch.float64)
    env = base if rule == "none" else TransformedEnv(
        base, CBFShield.for_env(base, mode="joint", backend=backend, connectivity_edges=rule)
    )
    td = env.reset()
    xs = side / 2 + spacing * (torch.arange(n, dtype=torch.float64) - (n - 1) / 2)
    low, high = 0.11 * side, 0.89 * side
    top = torch.zeros(episodes, dtype=torch.bool)
    covered = torch.zeros(episodes, dtype=torch.float64)
    steps = torch.full((episodes,), float(cfg.max_steps), dtype=torch.float64)
    connected = torch.ones(episodes, dtype=torch.bool)
    collision = torch.zeros(episodes, dtype=torch.bool)
    t0 = time.perf_counter()
    for t in range(cfg.max_steps):
        x, v = td["agents", "position"], td["agents", "velocity"]
        y = torch.where(top, high, low).view(-1, 1).expand(-1, n)
        target = torch.stack([xs.expand(episodes, n), y], -1)
        err = target - x
        top |= err.norm(dim=-1).amax(-1) < 0.7
        td["agents", "action"] = velocity_tracking_acceleration(
            2.0 * err, v, cfg.dt, cfg.v_max, cfg.u_max
        )
        td = env.step(td)
        nxt = td["next"]
        rate = (nxt["poi_coverage"] >= cfg.coverage_target).double().mean(-1)
        newly_done = (rate >= 1.0) & (covered < 1.0)
        steps = torch.where(newly_done, float(t + 1), steps)
        covered = torch.maximum(covered, rate)
        connected &= nxt["connected"].reshape(-1)
        collision |= nxt["collision"].reshape(-1)
        td = step_mdp(td)
    x = td["agents", "position"]
    spread = torch.cdist(x, x).flatten(1).amax(-1)
    return {
        "rule": rule,
        "spacing": spacing,
        "coverage": covered.mean().item(),
        "completed": (covered >= 1.0).double().mean().item(),
        "steps": steps.mean().item(),
        "final_spread_m": spread.median().item(),
        "connected_every_step": connected.double().mean().item(),
        "collision_episode": collision.double().mean().item(),
        "wall_s": time.perf_counter() - t0,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="a")
    ap.add_argument("--episodes", type=int, default=64)
    ap.add_argument("--spacing", type=float, nargs="+", default=[5.0])
    ap.add_argument("--rules", nargs="+", default=list(RULES), choices=RULES)
    ap.add_argument("--backend", default="daqp")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/bench_formation.json")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    rows = [
        sweep(args.scenario, rule, sp, args.episodes, args.seed, args.backend)
        for sp in args.spacing
        for rule in args.rules
    ]
    cols = ("rule", "spacing", "coverage", "completed", "steps", "final_spread_m",
            "connected_every_step", "collision_episode")
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(f"{r[c]:.3f}" if isinstance(r[c], float) else str(r[c]) for c in cols))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({
        "command": "python benchmarks/bench_formation.py " + " ".join(
            f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items() if k != "out"),
        "scenario": args.scenario, "episodes": args.episodes, "seed": args.seed,
        "machine": platform.platform(), "rows": rows,
    }, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
