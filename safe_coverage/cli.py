"""The ``safe-coverage`` command line.

Subcommands:
    rollout   run a controller on a scenario, print the metrics table, write JSON and
              a trajectory picture.
    train     train MARLSP, MADDPG or IQL (presets, overrides, TensorBoard/CSV logs,
              checkpoints, --resume).
    evaluate  Table I: every algorithm on every scenario, with 95% confidence intervals,
              next to the paper's values (Markdown, CSV, JSON).
    demo      the shipped MARLSP policy on scenario (a): metrics, picture, animation.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

__all__ = ["main", "build_parser"]


def _parse_overrides(items: list[str]) -> dict:
    """``["max_steps=200", "n_pois=10"]`` -> typed dict (ints, floats, bools, None)."""
    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"--set expects FIELD=VALUE, got {item!r}")
        k, v = item.split("=", 1)
        for cast in (int, float):
            try:
                out[k] = cast(v)
                break
            except ValueError:
                continue
        else:
            out[k] = {"true": True, "false": False, "none": None}.get(v.lower(), v)
    return out


def format_table(rows: dict[str, dict[str, dict[str, float]]], metrics: list[str]) -> str:
    """A plain-text table: one row per name, ``mean ± ci95`` per metric."""
    head = ["name", *metrics]
    body = [
        [name] + [f"{agg[m]['mean']:.3f} ± {agg[m]['ci95']:.3f}" if m in agg else "-" for m in metrics]
        for name, agg in rows.items()
    ]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths]), *map(line, body)])


def _make_policy(name: str, env):
    from .policies import GradientCoveragePolicy

    if name == "gradient":
        return GradientCoveragePolicy(env.config)
    if name == "random":
        return None
    if name == "zero":
        zero = env.full_action_spec.zero()

        def policy(td):
            return td.update(zero)

        return policy
    raise SystemExit(f"unknown policy {name!r}; choose from gradient, random, zero")


def cmd_rollout(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .envs import CoverageEnv, make_config
    from .evaluation import aggregate, episode_metrics
    from .viz import animate_trajectory, plot_trajectory

    overrides = _parse_overrides(args.set)
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    config = make_config(args.scenario, **overrides)
    env = CoverageEnv(config, num_envs=args.episodes, device=args.device, seed=args.seed)
    if args.shield != "none":
        from torchrl.envs import TransformedEnv

        from .shield import CBFShield

        env = TransformedEnv(env, CBFShield.for_env(env, mode=args.shield, backend=args.backend))
    policy = _make_policy(args.policy, env)
    bar = tqdm(total=config.max_steps, desc=f"rollout {args.policy} on ({args.scenario})",
               disable=args.quiet)
    t0 = time.perf_counter()

    class _Progress:
        def __call__(self, env_, td):
            bar.update(1)

    from torchrl.envs.utils import ExplorationType, set_exploration_type

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(config.max_steps, policy, break_when_any_done=False,
                              callback=_Progress())
    bar.close()
    per_episode = episode_metrics(rollout, config.coverage_target)
    agg = aggregate(per_episode)
    elapsed = time.perf_counter() - t0
    names = list(per_episode)
    print(format_table({f"{args.policy} ({args.scenario})": agg}, names[:4]))
    print(format_table({f"{args.policy} ({args.scenario})": agg}, names[4:]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "command": args.command_line,
        "scenario": args.scenario,
        "policy": args.policy,
        "shield": args.shield,
        "episodes": args.episodes,
        "seed": args.seed,
        "config": config.to_dict(),
        "metrics": agg,
        "per_episode": {k: v.tolist() for k, v in per_episode.items()},
        "wall_time_s": elapsed,
    }
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    pic = plot_trajectory(rollout, config, out / "trajectory.png",
                          title=f"{args.policy}, scenario ({args.scenario}), episode 0")
    written = [out / "metrics.json", pic]
    if args.gif:
        written.append(animate_trajectory(rollout, config, out / "trajectory.gif"))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from .training import Trainer, load_config, parse_override_items

    overrides = parse_override_items(args.set)
    overrides.update(algo=args.algo, scenario=args.scenario, seed=args.seed, logdir=args.logdir)
    if args.device:
        overrides["device"] = args.device
    if args.quiet:
        overrides["progress_bar"] = False
    cfg = load_config(args.preset, overrides)
    t0 = time.perf_counter()
    result = Trainer(cfg).train(resume=args.resume)
    last = result.get("last", {})
    summary = {
        "command": args.command_line,
        "counters": result["counters"],
        "wall_time_s": time.perf_counter() - t0,
        "final": {k: v for k, v in last.items() if k.startswith(("eval/", "train/"))},
    }
    Path(cfg.logdir, "summary.json").write_text(json.dumps(summary, indent=2))
    for k, v in sorted(summary["final"].items()):
        print(f"{k:40s} {v:.4g}")
    print(f"checkpoints in {Path(cfg.logdir, 'checkpoints')}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation.table import evaluate_cell, write_table

    algos = [a for a in args.algos.split(",") if a]
    scenarios = [s for s in args.scenarios.split(",") if s]
    overrides = _parse_overrides(args.set)
    ckpt = {}
    if args.checkpoint_dir:
        for a in algos:
            for sc in scenarios:
                f = Path(args.checkpoint_dir) / f"{a}_{sc}.pt"
                if f.is_file():
                    ckpt[(a, sc)] = f
    out = Path(args.out)
    t0 = time.perf_counter()
    cells = []
    for sc in scenarios:
        panels = []
        for a in algos:
            if not args.quiet:
                print(f"evaluating {a} on ({sc}) ...", flush=True)
            cell = evaluate_cell(a, sc, episodes=args.episodes, seed=args.seed,
                                 checkpoint=ckpt.get((a, sc)), device=args.device,
                                 gradient_max_steps=args.gradient_max_steps,
                                 env_overrides=overrides, keep_rollout=args.figures)
            if args.figures and cell.rollout is not None:
                from .viz import plot_trajectory

                plot_trajectory(cell.rollout, cell.config, out / f"trajectory_{a}_{sc}.png",
                                title=f"{a} on ({sc}), episode 0")
                panels.append((a, cell.rollout, cell.config))
            cells.append(cell)
        if args.figures and panels:
            from .viz import plot_comparison

            what = ", ".join(f"{k}={v}" for k, v in overrides.items())
            plot_comparison(panels, out / f"compare_{sc}.png",
                            suptitle=f"scenario ({sc}){' - ' + what if what else ''}, episode 0, seed {args.seed}")
    md = write_table(cells, out, meta={
        "command": args.command_line, "episodes": args.episodes, "seed": args.seed,
        "env_overrides": overrides, "wall_time_s": time.perf_counter() - t0},
        paper=not overrides)  # the paper's values are for its own environments only
    print(md)
    print(f"wrote {out}/table1.md, table1.csv, table1.json"
          + (" and the trajectory figures" if args.figures else ""))
    return 0


def cmd_ship(args: argparse.Namespace) -> int:
    """Slim a run's checkpoint into a shippable policy with its provenance (JSON beside it)."""
    from .evaluation.table import TABLE_COLUMNS, evaluate_cell
    from .training import load_checkpoint
    from .training.checkpoint import slim_checkpoint

    run = Path(args.run)
    src = run / "checkpoints" / args.checkpoint
    if not src.is_file():
        raise SystemExit(f"no checkpoint {src}; a run folder holds checkpoints/last.pt and final.pt")
    data = load_checkpoint(src)
    cfg = data["config"]
    name = args.name or f"{cfg['algo']}_{cfg['scenario']}"
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").is_file() else {}
    out = Path(args.out)
    provenance = {
        "checkpoint": f"{name}.pt",
        "command": summary.get("command", "unknown (no summary.json in the run folder)"),
        "seed": cfg["seed"], "scenario": cfg["scenario"], "algo": cfg["algo"],
        "git_commit_of_training_code": data.get("git_commit", "unknown"),
        "frames": data["counters"]["frames"], "updates": data["counters"]["updates"],
        "wall_time_s": summary.get("wall_time_s"), "source": str(src), "note": args.note,
    }
    dst = slim_checkpoint(src, out / f"{name}.pt", **provenance)
    cell = evaluate_cell(cfg["algo"], cfg["scenario"], episodes=args.episodes, seed=args.seed,
                         checkpoint=dst)
    provenance["config"] = cfg
    provenance[f"eval_{args.episodes}_episodes_seed{args.seed}"] = {
        k: cell.metrics[m] for k, m in TABLE_COLUMNS.items()} if cell.metrics else cell.note
    (out / f"{name}.json").write_text(json.dumps(provenance, indent=2) + "\n")
    print(json.dumps({k: v for k, v in provenance.items() if k != "config"}, indent=2))
    print(f"wrote {dst} ({dst.stat().st_size / 1024:.0f} KiB) and {out / (name + '.json')}")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from .evaluation import aggregate, run_episodes
    from .evaluation.table import shipped_checkpoint
    from .training import load_trained
    from .viz import animate_trajectory, plot_trajectory

    path = Path(args.checkpoint) if args.checkpoint else shipped_checkpoint("marlsp", args.scenario)
    if path is None or not path.is_file():
        raise SystemExit(
            f"no MARLSP checkpoint for scenario ({args.scenario}) is shipped; train one with "
            f"`safe-coverage train --algo marlsp --scenario {args.scenario}` and pass --checkpoint"
        )
    t0 = time.perf_counter()
    trained = load_trained(path)
    env = trained.make_env(num_envs=args.episodes, seed=args.seed)
    with torch.no_grad():
        metrics, rollout = run_episodes(env, trained.policy)
    agg = aggregate(metrics)
    cols = ["coverage_rate", "steps", "connectivity_episode", "collision_episode",
            "shield_intervention_rate", "shield_fallback_rate"]
    print(f"MARLSP ({path.name}) on scenario ({args.scenario}), {args.episodes} episodes, seed {args.seed}")
    print(format_table({"marlsp": agg}, [c for c in cols if c in agg]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg = env.base_env.config if hasattr(env, "base_env") else env.config
    written = [plot_trajectory(rollout, cfg, out / "trajectory.png",
                               title=f"MARLSP, scenario ({args.scenario}), episode 0"),
               animate_trajectory(rollout, cfg, out / "trajectory.gif")]
    (out / "metrics.json").write_text(json.dumps(
        {"checkpoint": str(path), "seed": args.seed, "metrics": agg}, indent=2))
    print("wrote " + ", ".join(str(p) for p in [*written, out / "metrics.json"]))
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from .envs import scenario_names

    p = argparse.ArgumentParser(prog="safe-coverage", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("rollout", help="run a controller and report the metrics")
    r.add_argument("--scenario", default="a", choices=scenario_names())
    r.add_argument("--policy", default="gradient", choices=["gradient", "random", "zero"])
    r.add_argument("--episodes", type=int, default=100, help="episodes, run as one batched env")
    r.add_argument("--max-steps", type=int, default=None, help="horizon T (default: the scenario's)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--device", default="cpu")
    r.add_argument("--shield", default="none", choices=["none", "joint", "decentralized"])
    r.add_argument("--backend", default="torch", help="QP backend of the shield")
    r.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override CoverageConfig fields")
    r.add_argument("--out", default="out/rollout")
    r.add_argument("--gif", action="store_true", help="also write an animated GIF")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(func=cmd_rollout)

    from .algorithms import ALGORITHMS

    t = sub.add_parser("train", help="train MARLSP / MADDPG / IQL")
    t.add_argument("--algo", default="marlsp", choices=sorted(ALGORITHMS))
    t.add_argument("--scenario", default="a", choices=scenario_names())
    t.add_argument("--preset", default="fast", help="preset name (fast, paper) or a YAML file")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--logdir", default="runs/default")
    t.add_argument("--device", default=None)
    t.add_argument("--resume", action="store_true", help="continue from LOGDIR/checkpoints/last.pt")
    t.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="override TrainConfig keys (env.FIELD=VALUE for the env config)")
    t.add_argument("--quiet", action="store_true")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="reproduce Table I")
    e.add_argument("--scenarios", default="a,b,c,d")
    e.add_argument("--algos", default="marlsp,maddpg,iql,gradient")
    e.add_argument("--episodes", type=int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--checkpoint-dir", default=None,
                   help="folder with ALGO_SCENARIO.pt files (default: the shipped ones)")
    e.add_argument("--gradient-max-steps", type=int, default=200)
    e.add_argument("--device", default="cpu")
    e.add_argument("--set", nargs="*", default=[], metavar="FIELD=VALUE",
                   help="override CoverageConfig fields, e.g. poi_layout=scattered (out of "
                        "distribution)")
    e.add_argument("--figures", action="store_true",
                   help="also write each cell's episode-0 trajectory and a side-by-side "
                        "comparison per scenario (Fig. 7-9)")
    e.add_argument("--out", default="out/table1")
    e.add_argument("--quiet", action="store_true")
    e.set_defaults(func=cmd_evaluate)

    sh = sub.add_parser("ship", help="slim a run's checkpoint into a shippable policy + provenance")
    sh.add_argument("run", help="the run folder (--logdir of safe-coverage train)")
    sh.add_argument("--checkpoint", default="final.pt", help="final.pt or last.pt")
    sh.add_argument("--name", default=None, help="file stem (default: ALGO_SCENARIO)")
    sh.add_argument("--out", default="safe_coverage/checkpoints")
    sh.add_argument("--episodes", type=int, default=100, help="evaluation episodes recorded")
    sh.add_argument("--seed", type=int, default=0)
    sh.add_argument("--note", default="")
    sh.set_defaults(func=cmd_ship)

    d = sub.add_parser("demo", help="the shipped MARLSP policy on scenario (a)")
    d.add_argument("--scenario", default="a", choices=scenario_names())
    d.add_argument("--episodes", type=int, default=10)
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--checkpoint", default=None, help="default: the shipped checkpoint")
    d.add_argument("--out", default="out/demo")
    d.set_defaults(func=cmd_demo)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser().parse_args(argv)
    args.command_line = " ".join(["safe-coverage", *argv])  # recorded with the outputs
    return args.func(args)


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
