"""Which assignment rules the lookahead planner picks, re-plan by re-plan.

Runs `LookaheadPlanner` (its nine default rules, behind the `NAME+shield` rows' shield)
on a batch of episodes and counts, at every re-plan, how many envs chose each rule
(`LookaheadPlanner.last_scores.argmax(-1)`); prints one table row per re-plan and, with
`--out`, writes the counts, the planner's coverage and the command as JSON. It shows
what a reactive rule would have to reproduce to plan as well.

Examples:
    OMP_NUM_THREADS=1 python tools/planner_choices.py --episodes 32 --seed 777
    OMP_NUM_THREADS=1 python tools/planner_choices.py --set poi_layout=scattered --out out/choices.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch


def rule_name(rule) -> str:
    """`greedy 5` / `hungarian 40`: the matching and the cohesion weight of a rule."""
    kind = type(rule).__name__.removesuffix("AssignmentPolicy").lower()
    return f"{kind} {rule.cohesion:g}"


def planner_choices(scenario: str = "a", *, episodes: int = 32, seed: int = 777,
                    horizon: int | str = "episode", replan_every: int = 20,
                    env_overrides: dict | None = None) -> dict:
    """Run the planner on `episodes` envs of `seed`; the rules chosen at every re-plan.

    Returns:
        `{"rules": [...], "replans": [{"step": t, "live": n, "counts": [...]}, ...],
        "coverage": ..., "steps": ...}` (`counts[r]`: envs that chose rule `r` at the
        re-plan of step `t`, among the `n` envs still in their episode with PoIs left).
    """
    from torchrl.envs import TransformedEnv

    from safe_coverage import CBFShield, CoverageEnv
    from safe_coverage.envs import make_config
    from safe_coverage.evaluation import aggregate, run_episodes
    from safe_coverage.policies.factory import controller_shield
    from safe_coverage.policies.lookahead import LookaheadPlanner

    cfg = make_config(scenario, **(env_overrides or {}))
    env = CoverageEnv(cfg, num_envs=episodes, seed=seed)
    env = TransformedEnv(env, CBFShield.for_env(env, **controller_shield()))
    planner = LookaheadPlanner(cfg, horizon=horizon, replan_every=replan_every,
                               shield_options=controller_shield())
    replans: list[dict] = []

    class Recorder(torch.nn.Module):
        """The planner, counting at each re-plan the envs still in their first episode
        with PoIs left (an env that finished early may restart; its choice is not counted)."""

        def __init__(self) -> None:
            super().__init__()
            self.t = 0

        def forward(self, td):
            live = (td.get("step_count").reshape(-1) == self.t) & \
                (td.get("poi_coverage") < cfg.coverage_target).any(-1)
            planner(td)
            if planner.last_scores is not None:
                counts = torch.bincount(planner.last_scores.argmax(-1)[live],
                                        minlength=len(planner.candidates))
                replans.append({"step": self.t, "live": int(live.sum()), "counts": counts.tolist()})
            self.t += 1
            return td

    metrics = aggregate(run_episodes(env, Recorder())[0])
    return {"rules": [rule_name(r) for r in planner.candidates], "replans": replans,
            "coverage": metrics["coverage_rate"]["mean"], "steps": metrics["steps"]["mean"]}


def main(argv: list[str] | None = None) -> int:
    from safe_coverage.envs import ConfigError, scenario_names
    from safe_coverage.overrides import OverrideError
    from safe_coverage.policies.lookahead import EPISODE
    from safe_coverage.training import parse_override_items

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default="a", choices=scenario_names())
    p.add_argument("--episodes", type=int, default=32, help="episodes, as one batched env")
    p.add_argument("--seed", type=int, default=777, help="seed of the env generator")
    p.add_argument("--horizon", default=EPISODE,
                   help=f"simulated steps ahead, or {EPISODE!r} (to the episode's end)")
    p.add_argument("--replan-every", type=int, default=20, help="steps between re-plans")
    p.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="CoverageConfig fields, e.g. poi_layout=scattered spawn_region=fixed")
    p.add_argument("--out", default=None, help="write the counts as JSON here (refused if "
                                               "the file exists)")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        if args.horizon != EPISODE and not args.horizon.isdigit():
            raise ValueError(f"--horizon {args.horizon!r}: a number of steps >= 1 or {EPISODE!r}")
        horizon = args.horizon if args.horizon == EPISODE else int(args.horizon)
        overrides = parse_override_items(args.set, scope="env")
        if args.out and Path(args.out).exists():
            raise ValueError(f"--out {args.out} already exists; choose another file")
        result = planner_choices(args.scenario, episodes=args.episodes, seed=args.seed,
                                 horizon=horizon, replan_every=args.replan_every,
                                 env_overrides=overrides)
    except (ValueError, TypeError, ConfigError, OverrideError) as exc:
        print(f"planner_choices: error: {exc}", file=sys.stderr)
        return 2
    width = max(len(r) for r in result["rules"])
    print(f"planner ({args.scenario}) {' '.join(args.set)}: coverage {result['coverage']:.3f}, "
          f"steps {result['steps']:.1f}, {args.episodes} episodes, seed {args.seed}")
    print(f"{'step':>5} {'live':>5} " + " ".join(f"{r:>{width}}" for r in result["rules"]))
    for rp in result["replans"]:
        print(f"{rp['step']:>5} {rp['live']:>5} " + " ".join(f"{c:>{width}}" for c in rp["counts"]))
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(
            {"command": " ".join(["python tools/planner_choices.py", *(argv or sys.argv[1:])]),
             **result}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
