"""The `safe-coverage` command line: rollout, train, evaluate, ship, demo.

Subcommands:
    rollout   run a controller on a scenario, print the metrics table, write JSON and
              a trajectory picture.
    train     train an algorithm (presets, typed overrides, TensorBoard/CSV logs,
              checkpoints, --resume) into a run folder of its own.
    evaluate  Table I: every algorithm on every scenario, with 95% confidence intervals,
              next to the paper's values (Markdown, CSV, JSON).
    ship      slim a run's checkpoint into a shippable policy with its provenance.
    demo      a shipped (or given) policy on its scenario: metrics, picture, animation.

User errors (a bad flag or value, a missing file, an invalid configuration) print one
line, `safe-coverage: error: ...`, and exit with status 2; `--debug` shows the
traceback instead.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
import warnings
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:
    from .shield import ShieldSpec

__all__ = ["main", "build_parser", "format_table", "CLIError"]

PROG = "safe-coverage"


class CLIError(Exception):
    """A user error of the command line (printed as one line, exit status 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: what is wrong and where to read more."""

    def error(self, message: str) -> None:  # argparse's hook; never returns
        self.exit(2, f"{PROG}: error: {message} (see `{self.prog} --help`)\n")


class _Formatter(argparse.ArgumentDefaultsHelpFormatter):
    """Help that shows every default worth showing (not those of flags or empty ones)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        if action.default in (None, False, "", [], argparse.SUPPRESS):
            return action.help or ""
        return super()._get_help_string(action)


def _user_errors() -> tuple[type[BaseException], ...]:
    from .envs.config import ConfigError
    from .overrides import OverrideError
    from .training.checkpoint import CheckpointError
    from .training.config import TrainConfigError

    return CLIError, ConfigError, TrainConfigError, CheckpointError, OverrideError, FileNotFoundError


def _say(args: argparse.Namespace, *lines: str) -> None:
    if not getattr(args, "quiet", False):
        for line in lines:
            print(line, flush=True)


def format_table(rows: dict[str, dict[str, dict[str, float]]], metrics: list[str]) -> str:
    """A plain-text table: one row per name, `mean ± ci95` per metric (the mean and
    `n=1` for a single episode)."""
    from .evaluation import format_mean_ci

    head = ["name", *metrics]
    body = [[name] + [format_mean_ci(agg[m]) if m in agg else "-" for m in metrics]
            for name, agg in rows.items()]
    widths = [max(len(r[i]) for r in [head, *body]) for i in range(len(head))]
    line = lambda r: "  ".join(c.ljust(w) for c, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(head), line(["-" * w for w in widths]), *map(line, body)])


def _env_overrides(args: argparse.Namespace) -> dict:
    from .training.config import parse_override_items

    return parse_override_items(args.set, scope="env")


def _add_controller_options(p: argparse.ArgumentParser, where: str) -> None:
    p.add_argument("--controller-options", nargs="*", default=[], metavar="NAME.KEY=VALUE",
                   help=f"keyword arguments of a hand-made controller{where}; values are YAML "
                        "(e.g. lookahead.horizon=episode lookahead.replan_every=20)")


def _controller_options(items: list[str], algos: list[str], scenarios: list[str]) -> dict[str, dict]:
    """`NAME.KEY=VALUE` items -> `{NAME: {KEY: VALUE}}` (values read as YAML), each
    checked against the controller's keywords at once, for every scenario the command
    runs."""
    from .envs import make_config
    from .overrides import OverrideError, split_item
    from .policies import controller_names
    from .policies.factory import controller_for

    out: dict[str, dict] = {}
    for item in items:
        try:
            key, value = split_item(item)
        except OverrideError as exc:
            raise CLIError(f"--controller-options: {exc}") from None
        name, dot, option = key.partition(".")
        if not dot or not option or name not in controller_names():
            raise CLIError(f"--controller-options {item}: expected NAME.KEY=VALUE with NAME one of "
                           f"{controller_names()} (e.g. lookahead.horizon=episode)")
        if not any(a.removesuffix("+shield") == name for a in algos):
            raise CLIError(f"--controller-options {item}: {name} is not a controller this command "
                           f"runs ({', '.join(algos)})")
        out.setdefault(name, {})[option] = value
    for name in out:
        for sc in scenarios:
            try:
                controller_for(name, make_config(sc), sc, None, out)
            except (TypeError, ValueError) as exc:
                raise CLIError(f"--controller-options for {name} on ({sc}): {exc}") from None
    return out


def _check_backend(name: str) -> None:
    from .shield.backends import get_backend

    try:
        get_backend(name)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _quiet_torchrl(args: argparse.Namespace) -> None:
    """TorchRL logs INFO lines on first use; keep them out of progress bars and --quiet."""
    import logging

    logging.getLogger("torchrl").setLevel(logging.WARNING)


def _make_policy(name: str, env, scenario: str, shield_options: ShieldSpec | None = None,
                 options: dict | None = None):
    from .policies import controller_names
    from .policies.factory import controller_for

    if name in controller_names():
        base = env.base_env if hasattr(env, "base_env") else env
        return controller_for(name, base.config, scenario, shield_options, options)
    if name == "random":
        return None
    zero = env.full_action_spec.zero()

    def policy(td):
        return td.update(zero)

    return policy


def _positive_int(text: str) -> int:
    """argparse type of a count: an integer >= 1 (argparse names the option in its error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is not >= 1")
    return value


def _check_device(device: str | None) -> None:
    """A one-line error for a device this torch cannot use (before any env is built)."""
    if device is None:
        return
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise CLIError(f"--device {device!r}: not a torch device (e.g. cpu, cuda, cuda:1)") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise CLIError(f"--device {device}: CUDA is not available to this torch "
                       f"({torch.__version__}); use --device cpu")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise CLIError(f"--device {device}: this machine has {torch.cuda.device_count()} CUDA "
                       "device(s)")


def _claim_outputs(args: argparse.Namespace, *paths: Path) -> None:
    """Refuse, before any work, to replace the files of an earlier command unless --overwrite."""
    taken = [p for p in paths if p.exists()]
    if taken and not args.overwrite:
        raise CLIError(f"{taken[0]} already exists (an earlier result); pass --overwrite to "
                       "replace it, or another --out")


def cmd_rollout(args: argparse.Namespace) -> int:
    """Run a controller on a scenario; print and write its metrics and a picture."""
    from .envs import CoverageEnv, make_config
    from .evaluation import aggregate, run_episodes
    from .shield import ShieldSpec, shielded_env
    from .viz import animate_trajectory, plot_trajectory

    overrides = _env_overrides(args)
    options = _controller_options(args.controller_options, [args.policy], [args.scenario])
    if args.max_steps is not None:
        overrides["max_steps"] = args.max_steps
    config = make_config(args.scenario, **overrides)
    out = Path(args.out)
    _claim_outputs(args, out / "metrics.json", out / "trajectory.png",
                   *([out / "trajectory.gif"] if args.gif else []))
    _check_device(args.device)
    if args.shield == "none":
        given = [f for f, v in (("--backend", args.backend),
                                ("--connectivity-edges", args.connectivity_edges)) if v is not None]
        if given:
            raise CLIError(f"{' and '.join(given)} set the shield, which runs only with "
                           "--shield joint or --shield decentralized")
        shield = None
    else:
        shield = {"mode": args.shield, "backend": args.backend or "torch",
                  "connectivity_edges": args.connectivity_edges or "critical"}
        _check_backend(shield["backend"])
    _quiet_torchrl(args)
    spec = None if shield is None else ShieldSpec.from_options(shield, where="rollout")
    env = CoverageEnv(config, num_envs=args.episodes, device=args.device, seed=args.seed)
    if spec is not None:
        try:
            env = shielded_env(env, spec)
        except ValueError as exc:  # a setting the shield refuses for this team, named
            raise CLIError(str(exc)) from None
    policy = _make_policy(args.policy, env, args.scenario, spec, options)
    t0 = time.perf_counter()
    per_episode, rollout = run_episodes(
        env, policy, max_steps=config.max_steps, coverage_target=config.coverage_target,
        deterministic=True,
        progress=None if args.quiet else f"rollout {args.policy} on ({args.scenario})")
    agg = aggregate(per_episode)
    elapsed = time.perf_counter() - t0
    names = list(per_episode)
    label = f"{args.policy} ({args.scenario})"
    _say(args, format_table({label: agg}, names[:4]), format_table({label: agg}, names[4:]))
    out.mkdir(parents=True, exist_ok=True)
    result = {
        "command": args.command_line,
        "scenario": args.scenario,
        "policy": args.policy,
        "controller_options": options,
        "shield": args.shield,
        "shield_options": shield,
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
    _say(args, "wrote " + ", ".join(str(p) for p in written))
    return 0


def _run_folder(args: argparse.Namespace) -> Path:
    """The run folder of `train`: unique by default; a used one only with --resume or
    --overwrite; --resume needs the folder's last checkpoint (and creates nothing)."""
    if args.resume and args.overwrite:
        raise CLIError("--resume continues a run and --overwrite deletes it; pass one of them")
    if args.logdir is None:
        if args.resume:
            raise CLIError("--resume needs --logdir, the folder of the run to continue")
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
        base = Path("runs") / f"{args.algo}_{args.scenario}_s{args.seed}_{stamp}"
        logdir, k = base, 2
        while logdir.exists():
            logdir, k = Path(f"{base}-{k}"), k + 1
        return logdir
    logdir = Path(args.logdir)
    if args.resume:
        last = logdir / "checkpoints" / "last.pt"
        if not last.is_file():
            what = "does not exist" if not logdir.exists() else f"has no {last.relative_to(logdir)}"
            raise CLIError(f"--resume: the run folder {logdir} {what}; nothing to continue")
        return logdir
    if logdir.exists() and any(logdir.iterdir()):
        if not args.overwrite:
            raise CLIError(f"the run folder {logdir} is already used; pass --resume to continue "
                           "it, --overwrite to replace it, or another --logdir")
        from .training import is_run_folder

        if not is_run_folder(logdir):
            raise CLIError(f"--overwrite: {logdir} is not a run folder (no config.json or "
                           "checkpoints/); refusing to delete it")
        shutil.rmtree(logdir)
    return logdir


def cmd_train(args: argparse.Namespace) -> int:
    """Train one algorithm on one scenario into a run folder."""
    from .training import Trainer, load_config, parse_override_items

    overrides = parse_override_items(args.set)
    logdir = _run_folder(args)
    overrides.update(algo=args.algo, scenario=args.scenario, seed=args.seed, logdir=str(logdir))
    if args.device:
        _check_device(args.device)
        overrides["device"] = args.device
    if args.collector:
        overrides["collector"] = args.collector
    if args.quiet:
        overrides["progress_bar"] = False
    cfg = load_config(args.preset, overrides)
    if cfg.algo == "marlsp":
        _check_backend(cfg.shield_backend)
    _quiet_torchrl(args)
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
    _say(args, *(f"{k:40s} {v:.4g}" for k, v in sorted(summary["final"].items())),
         f"run folder {cfg.logdir} (checkpoints in {Path(cfg.logdir, 'checkpoints')})")
    return 0


def _split_names(text: str) -> list[str]:
    return [n.strip() for n in text.split(",") if n.strip()]


def _evaluation_seeds(args: argparse.Namespace) -> list[int]:
    """`--seeds 777,5555,9001` or `--seed N` (default 0) as a list; both is an error."""
    if args.seeds is None:
        return [0 if args.seed is None else args.seed]
    if args.seed is not None:
        raise CLIError("pass --seed or --seeds, not both")
    try:
        seeds = [int(s) for s in _split_names(args.seeds)]
    except ValueError:
        raise CLIError(f"--seeds {args.seeds!r}: comma-separated integers, e.g. 777,5555,9001") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise CLIError(f"--seeds {args.seeds!r}: distinct integers, e.g. 777,5555,9001")
    return seeds


def cmd_evaluate(args: argparse.Namespace) -> int:
    """Table I: every algorithm on every scenario, next to the paper's values."""
    from .experiments import check_names, evaluate_cell, find_checkpoints, write_table

    algos, scenarios = _split_names(args.algos), _split_names(args.scenarios)
    try:
        check_names(algos, scenarios)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    overrides = _env_overrides(args)
    options = _controller_options(args.controller_options, algos, scenarios)
    _check_device(args.device)
    seeds = _evaluation_seeds(args)
    checkpoints = find_checkpoints(algos, scenarios, args.checkpoint_dir)
    out = Path(args.out)
    figures = ([out / f"trajectory_{a}_{sc}.png" for sc in scenarios for a in algos]
               + [out / f"compare_{sc}.png" for sc in scenarios]) if args.figures else []
    _claim_outputs(args, *(out / f"table1.{ext}" for ext in ("md", "csv", "json")), *figures)
    _quiet_torchrl(args)
    t0 = time.perf_counter()
    cells = []
    for sc in scenarios:
        panels = []
        for a in algos:
            _say(args, f"evaluating {a} on ({sc}) ...")
            by_seed = {"seeds": seeds} if len(seeds) > 1 else {"seed": seeds[0]}
            cell = evaluate_cell(a, sc, episodes=args.episodes, **by_seed,
                                 checkpoint=checkpoints.get((a, sc)), device=args.device,
                                 gradient_max_steps=args.gradient_max_steps,
                                 env_overrides=overrides, keep_rollout=args.figures,
                                 controller_options=options)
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
                            suptitle=f"scenario ({sc}){' - ' + what if what else ''}, episode 0, seed {seeds[0]}")
    md = write_table(cells, out, meta={
        "command": args.command_line, "episodes": args.episodes, "seed": seeds[0],
        "seeds": seeds,
        "checkpoint_dir": args.checkpoint_dir, "env_overrides": overrides,
        "controller_options": options, "wall_time_s": time.perf_counter() - t0},
        paper=not overrides)  # the paper's values are for its own environments only
    _say(args, md, f"wrote {out}/table1.md, table1.csv, table1.json"
         + (" and the trajectory figures" if args.figures else ""))
    return 0


def cmd_ship(args: argparse.Namespace) -> int:
    """Slim a run's checkpoint into a shippable policy with its provenance (JSON beside it)."""
    from .evaluation.metrics import format_mean_ci
    from .experiments import ship_run

    run = Path(args.run)
    out = Path(args.out) if args.out else run / "shipped"
    _quiet_torchrl(args)
    try:
        provenance = ship_run(run, out, checkpoint=args.checkpoint, name=args.name,
                              episodes=args.episodes, seed=args.seed, note=args.note,
                              overwrite=args.overwrite)
    except FileExistsError as exc:
        raise CLIError(str(exc)) from None
    name = Path(provenance["checkpoint"]).stem
    key = f"eval_{args.episodes}_episodes_seed{args.seed}"
    result = provenance.get(key)
    if isinstance(result, dict):
        result = ", ".join(f"{k} {format_mean_ci(v)}" for k, v in result.items())
    _say(args, f"{name}: {provenance.get('frames')} frames; {args.episodes} episodes of seed "
               f"{args.seed}: {result}",
         f"wrote {out / (name + '.pt')} and {out / (name + '.json')} (the run's command, "
         "config, commit and this evaluation)")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """A trained policy on its scenario: metrics, a picture and an animation."""
    from .algorithms.encoders import fit_policy_to_env
    from .checkpoints import checkpoint_label
    from .evaluation import aggregate, run_episodes
    from .experiments import shipped_checkpoint
    from .training import load_trained
    from .viz import animate_trajectory, plot_trajectory

    if args.checkpoint:
        path = Path(args.checkpoint)
        if path.is_dir():
            final = next((p for p in (path / "checkpoints" / "final.pt", path / "final.pt")
                          if p.is_file()), None)
            hint = f"; pass a file, e.g. {final}" if final else "; pass a checkpoint file"
            raise CLIError(f"--checkpoint {path} is a folder{hint}")
        if not path.is_file():
            raise CLIError(f"--checkpoint {path} does not exist")
    else:
        scenario = args.scenario or "a"
        path = shipped_checkpoint("marlsp", scenario)
        if path is None:
            raise CLIError(
                f"no MARLSP checkpoint is shipped for scenario ({scenario}); train one with "
                f"`safe-coverage train --algo marlsp --scenario {scenario}` and pass --checkpoint")
    overrides = _env_overrides(args)
    out = Path(args.out)
    _claim_outputs(args, *(out / f for f in ("trajectory.png", "trajectory.gif", "metrics.json")))
    _quiet_torchrl(args)
    t0 = time.perf_counter()
    trained = load_trained(path)
    algo, scenario = trained.config.algo, trained.config.scenario
    if args.scenario is not None and args.scenario != scenario:
        raise CLIError(f"--checkpoint {path.name} was trained on scenario ({scenario}), "
                       f"not ({args.scenario}); drop --scenario or pass a checkpoint of ({args.scenario})")
    env_kwargs = ({"env_overrides": {**trained.config.env_overrides, **overrides}}
                  if overrides else {})
    env = trained.make_env(num_envs=args.episodes, seed=args.seed, **env_kwargs)
    try:
        fit_policy_to_env(trained.policy, env.base_env.config if hasattr(env, "base_env")
                          else env.config)
    except ValueError as exc:
        raise CLIError(f"--checkpoint {path.name}: {exc}") from None
    with torch.no_grad():
        metrics, rollout = run_episodes(env, trained.policy)
    agg = aggregate(metrics)
    cols = ["coverage_rate", "steps", "connectivity_episode", "collision_episode",
            "shield_intervention_rate", "shield_fallback_rate"]
    title = f"{algo.upper()} ({path.name})"
    _say(args, f"{title} on scenario ({scenario}), {args.episodes} episodes, seed {args.seed}",
         format_table({algo: agg}, [c for c in cols if c in agg]))
    out.mkdir(parents=True, exist_ok=True)
    cfg = env.base_env.config if hasattr(env, "base_env") else env.config
    written = [plot_trajectory(rollout, cfg, out / "trajectory.png",
                               title=f"{algo.upper()}, scenario ({scenario}), episode 0"),
               animate_trajectory(rollout, cfg, out / "trajectory.gif")]
    (out / "metrics.json").write_text(json.dumps(
        {"command": args.command_line, "checkpoint": checkpoint_label(path), "algo": algo,
         "scenario": scenario, "episodes": args.episodes, "seed": args.seed,
         "env_overrides": overrides, "metrics": agg}, indent=2))
    _say(args, "wrote " + ", ".join(str(p) for p in [*written, out / "metrics.json"]),
         f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def _common() -> argparse.ArgumentParser:
    c = argparse.ArgumentParser(add_help=False)
    c.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                   help="show the traceback of an error")
    return c


def _add_set(p: argparse.ArgumentParser, what: str,
             example: str = "n_pois=10, spawn_center=[5,5], poi_layout=scattered") -> None:
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help=f"{what}; values are YAML, coerced to the field's type (e.g. {example})")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every subcommand (the CLI reference page is generated from it)."""
    from . import __version__
    from .algorithms import ALGORITHMS
    from .envs import scenario_names, swarm_scenario_names
    from .policies import controller_names
    from .shield.constraints.connectivity import EDGE_RULES
    from .training import preset_names
    from .training.distributed import COLLECTORS

    fmt = _Formatter
    common = [_common()]
    p = _Parser(prog=PROG, description=__doc__.splitlines()[0].replace("`", ""),
                epilog="Run `safe-coverage COMMAND --help` for the options of a command.",
                formatter_class=fmt, parents=common)
    p.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", parser_class=_Parser)

    r = sub.add_parser("rollout", help="run a controller and report the metrics",
                       description="Run a controller on a scenario (all episodes as one batched "
                                   "env); print the metrics, write metrics.json and a trajectory "
                                   "picture.", formatter_class=fmt, parents=common)
    r.add_argument("--scenario", default="a", choices=[*scenario_names(), *swarm_scenario_names()],
                   help="scenario preset: the paper's, or a team of the swarm family "
                        "(docs/coverage.md, 'Teams of any size'; beyond 64 UAVs "
                        "--shield decentralized --connectivity-edges mst)")
    r.add_argument("--policy", default="gradient", choices=[*controller_names(), "random", "zero"],
                   help="a registered controller (safe_coverage.policies), or random / zero "
                        "accelerations")
    r.add_argument("--episodes", type=_positive_int, default=100, help="episodes, run as one batched env")
    r.add_argument("--max-steps", type=_positive_int, default=None,
                   help="horizon T (default: the scenario's)")
    r.add_argument("--seed", type=int, default=0, help="seed of the env generator")
    r.add_argument("--device", default="cpu", help="device of the env (and the shield)")
    r.add_argument("--shield", default="none", choices=["none", "joint", "decentralized"],
                   help="CBF shield mode (none: unshielded)")
    r.add_argument("--backend", default=None, help="QP backend of the shield (default torch; "
                                                   "needs --shield)")
    r.add_argument("--connectivity-edges", default=None, choices=list(EDGE_RULES),
                   help="the shield's connectivity edges (needs --shield): critical (the paper's, "
                        "the default), all, or mst (a spanning tree: evaluate's NAME+shield rows)")
    _add_controller_options(r, " (the --policy)")
    _add_set(r, "CoverageConfig fields (FIELD or env.FIELD)")
    r.add_argument("--out", default="out/rollout", help="output folder")
    r.add_argument("--gif", action="store_true", help="also write an animated GIF")
    r.add_argument("--overwrite", action="store_true",
                   help="replace the files of an earlier command in --out")
    r.add_argument("--quiet", action="store_true", help="print nothing (errors still print)")
    r.set_defaults(func=cmd_rollout)

    t = sub.add_parser("train", help="train an algorithm into a run folder",
                       description="Train one algorithm on one scenario. Every run gets its own "
                                   "folder: a used folder is refused unless --resume or "
                                   "--overwrite.", formatter_class=fmt, parents=common)
    t.add_argument("--algo", default="marlsp", choices=sorted(ALGORITHMS), help="algorithm")
    t.add_argument("--scenario", default="a", choices=scenario_names(), help="scenario preset")
    t.add_argument("--preset", default="fast",
                   help=f"preset name ({', '.join(preset_names())}) or a YAML file")
    t.add_argument("--seed", type=int, default=0, help="seed of torch, numpy, python and the envs")
    t.add_argument("--logdir", default=None,
                   help="run folder (default: a new runs/ALGO_SCENARIO_sSEED_TIMESTAMP)")
    t.add_argument("--device", default=None, help="device of the networks and envs "
                                                  "(default: the preset's)")
    t.add_argument("--collector", default=None, choices=COLLECTORS,
                   help="where the envs run (default: the preset's): sync in this process, "
                        "async in one worker, multi_sync / multi_async in --set num_workers=N "
                        "local workers, ray in N Ray actors (--set ray_address=HOST:6379 for "
                        "an existing cluster; docs/cluster.md)")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --logdir from its checkpoints/last.pt")
    t.add_argument("--overwrite", action="store_true",
                   help="delete the run already in --logdir and start again")
    _add_set(t, "TrainConfig keys, env.FIELD for the env config, shield.KEY for the shield",
             "lr_actor=1e-3, time_budget_s=600, env.n_pois=10, shield.connectivity_edges=mst")
    t.add_argument("--quiet", action="store_true", help="no progress bar, print nothing")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="reproduce Table I",
                       description="Every algorithm on every scenario with 95% confidence "
                                   "intervals, next to the paper's values; each row names the "
                                   "checkpoint it evaluated.", formatter_class=fmt, parents=common)
    e.add_argument("--scenarios", default="a,b,c,d", help="comma-separated scenarios "
                                                          f"({', '.join(scenario_names())})")
    e.add_argument("--algos", default="marlsp,maddpg,iql,gradient",
                   help="comma-separated algorithms (learned ones and controllers)")
    e.add_argument("--episodes", type=_positive_int, default=100, help="episodes per cell")
    e.add_argument("--seed", type=int, default=None,
                   help="seed of the PoI layouts (same for every cell; default 0)")
    e.add_argument("--seeds", default=None,
                   help="comma-separated evaluation seeds instead of --seed (e.g. 777,5555,9001): "
                        "--episodes on each, cells report the pooled mean and 95%% CI, the data "
                        "files each seed's values")
    e.add_argument("--checkpoint-dir", default=None,
                   help="folder holding ALGO_SCENARIO.pt for every learned cell "
                        "(default: the shipped checkpoints)")
    e.add_argument("--gradient-max-steps", type=_positive_int, default=200,
                   help="horizon of the gradient controller")
    e.add_argument("--device", default="cpu", help="device of the envs and policies")
    _add_controller_options(e, ", for NAME and NAME+shield")
    _add_set(e, "CoverageConfig fields (FIELD or env.FIELD), e.g. poi_layout=scattered for an "
                "out-of-distribution test")
    e.add_argument("--figures", action="store_true",
                   help="also write each cell's episode-0 trajectory and a side-by-side "
                        "comparison per scenario (Fig. 7-9)")
    e.add_argument("--out", default="out/table1", help="output folder")
    e.add_argument("--overwrite", action="store_true",
                   help="replace the files of an earlier command in --out")
    e.add_argument("--quiet", action="store_true", help="print nothing (errors still print)")
    e.set_defaults(func=cmd_evaluate)

    sh = sub.add_parser("ship", help="slim a run's checkpoint into a shippable policy",
                        description="Slim a run's checkpoint (config + policy weights) and write "
                                    "its provenance and an evaluation beside it.",
                        formatter_class=fmt, parents=common)
    sh.add_argument("run", help="the run folder (--logdir of safe-coverage train)")
    sh.add_argument("--checkpoint", default="final.pt", choices=["final.pt", "last.pt"],
                    help="which checkpoint of the run")
    sh.add_argument("--name", default=None, help="file stem (default: ALGO_SCENARIO)")
    sh.add_argument("--out", default=None, help="output folder (default: RUN/shipped)")
    sh.add_argument("--episodes", type=_positive_int, default=100, help="evaluation episodes recorded")
    sh.add_argument("--seed", type=int, default=0, help="seed of the recorded evaluation")
    sh.add_argument("--note", default="", help="free text stored with the provenance")
    sh.add_argument("--overwrite", action="store_true",
                    help="replace a NAME.pt / NAME.json already in --out")
    sh.add_argument("--quiet", action="store_true", help="print nothing (errors still print)")
    sh.set_defaults(func=cmd_ship)

    d = sub.add_parser("demo", help="a trained policy on its scenario",
                       description="Run the shipped MARLSP policy (or --checkpoint) on its "
                                   "scenario: metrics, a picture and an animated GIF.",
                       formatter_class=fmt, parents=common)
    d.add_argument("--scenario", default=None, choices=scenario_names(),
                   help="scenario of the shipped MARLSP policy (default: a; with --checkpoint: "
                        "the checkpoint's)")
    d.add_argument("--episodes", type=_positive_int, default=10, help="episodes, run as one batched env")
    d.add_argument("--seed", type=int, default=0, help="seed of the env generator")
    d.add_argument("--checkpoint", default=None, help="a checkpoint file (default: shipped)")
    _add_set(d, "CoverageConfig fields (FIELD or env.FIELD)")
    d.add_argument("--out", default="out/demo", help="output folder")
    d.add_argument("--overwrite", action="store_true",
                   help="replace the files of an earlier command in --out")
    d.add_argument("--quiet", action="store_true", help="print nothing (errors still print)")
    d.set_defaults(func=cmd_demo)
    return p


def _one_line(exc: BaseException) -> str:
    return "; ".join(line.strip() for line in str(exc).splitlines() if line.strip()) or repr(exc)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """A warning on the command line: one line naming what it is about, no source line."""
    print(f"{PROG}: warning: {_one_line(message)}", file=sys.stderr if file is None else file)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (2 for a user error)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help, --version, or a parse error (already printed)
        return exc.code if isinstance(exc.code, int) else 2
    args.command_line = " ".join([PROG, *argv])  # recorded with the outputs
    try:
        with warnings.catch_warnings():
            if getattr(args, "quiet", False):
                warnings.simplefilter("ignore")  # --quiet prints nothing but errors
            elif not debug:
                warnings.showwarning = _one_line_warning
            return args.func(args)
    except _user_errors() as exc:
        if debug:
            raise
        print(f"{PROG}: error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
