"""What a trained shielded policy's training signal sees: how often the connectivity
reward would fire, and how much the shield corrects.

Rolls out a checkpoint's policy in its own (shielded) evaluation env and reports, over
the steps before each episode ends: the fraction of steps whose team has a spanning-tree
link longer than `R_c - delta` (the steps on which `R^con` with the radius buffer `delta`
fires; `--delta 0` counts disconnections), the fraction of agent-steps the shield changed
the action, the mean correction `||u_safe - u_nominal||` over all agent-steps, the
fallback rate, and the coverage. `delta` is the probe's, not the checkpoint's, so that
checkpoints trained with different buffers are measured on one ruler.

Examples:
    OMP_NUM_THREADS=1 python tools/signal_stats.py runs/a/checkpoints/final.pt --episodes 100 --seed 4321
    OMP_NUM_THREADS=1 python tools/signal_stats.py a.pt b.pt --delta 0.5 --out out/signal.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def signal_stats(checkpoint: str | Path, *, episodes: int = 100, seed: int = 4321,
                 delta: float = 0.5) -> dict:
    """The signal statistics of `checkpoint` over `episodes` episodes of `seed`.

    Returns:
        `{"coverage", "rcon_fire_rate", "intervention_rate", "mean_correction",
        "fallback_rate", "steps"}`; rates are over the steps (agent-steps for the
        shield's per-agent outputs) before each episode's end.
    """
    from safe_coverage.envs.model import compensated_position, connectivity_penalty
    from safe_coverage.evaluation import run_episodes
    from safe_coverage.training import load_trained

    trained = load_trained(checkpoint)
    env = trained.make_env(num_envs=episodes, seed=seed)
    cfg = env.base_env.config if hasattr(env, "base_env") else env.config
    metrics, ro = run_episodes(env, trained.policy)
    done = ro["next", "done"].squeeze(-1)  # [B, T]
    # a step counts while its episode is running: no done at an earlier step
    live = torch.cat([torch.ones_like(done[:, :1]), ~done[:, :-1]], 1).cumprod(1).bool()
    pos, vel = ro["next", "agents", "position"], ro["next", "agents", "velocity"]
    xi = compensated_position(pos, vel, cfg.dt)  # [B, T, N, 2], the reward's positions
    probe = cfg.replace(connectivity_radius_buffer=delta)
    B, T = live.shape
    _, low = connectivity_penalty(probe, xi.reshape(B * T, *xi.shape[2:]))
    fire = low.reshape(B, T)
    agents = ro["agents"]
    out = {"coverage": float(metrics["coverage_rate"].mean()),
           "rcon_fire_rate": float(fire[live].float().mean()),
           "steps": int(live.sum())}
    if "shield_intervened" in agents.keys():
        live_a = live.unsqueeze(-1).expand_as(agents["shield_intervened"].squeeze(-1))
        out["intervention_rate"] = float(agents["shield_intervened"].squeeze(-1)[live_a].float().mean())
        corr = agents["shield_correction"]
        corr = corr.norm(dim=-1) if corr.shape[-1] == 2 else corr.squeeze(-1)
        out["mean_correction"] = float(corr[live_a].mean())
        out["fallback_rate"] = float(ro["shield_fallback"].squeeze(-1)[live].float().mean())
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("checkpoints", nargs="+", help="checkpoint files (.pt)")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=4321)
    p.add_argument("--delta", type=float, default=0.5,
                   help="radius buffer of the probe's R^con (metres; 0: disconnection)")
    p.add_argument("--out", type=Path, help="write the rows and the command as JSON")
    args = p.parse_args(argv)
    if args.out is not None and args.out.exists():
        print(f"error: --out {args.out} exists; choose another path", file=sys.stderr)
        return 2
    rows = []
    print("| checkpoint | coverage | R^con fires | intervened | mean correction | fallback |")
    print("|---|---|---|---|---|---|")
    for ckpt in args.checkpoints:
        if not Path(ckpt).is_file():
            print(f"error: checkpoint {ckpt} does not exist", file=sys.stderr)
            return 2
        r = signal_stats(ckpt, episodes=args.episodes, seed=args.seed, delta=args.delta)
        rows.append({"checkpoint": str(ckpt), **r})
        print(f"| {ckpt} | {r['coverage']:.3f} | {r['rcon_fire_rate']:.1%} | "
              f"{r.get('intervention_rate', float('nan')):.1%} | "
              f"{r.get('mean_correction', float('nan')):.3f} | {r.get('fallback_rate', float('nan')):.1%} |")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"command": "python tools/signal_stats.py " + " ".join(
            sys.argv[1:] if argv is None else argv), "episodes": args.episodes, "seed": args.seed,
            "delta": args.delta, "rows": rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
