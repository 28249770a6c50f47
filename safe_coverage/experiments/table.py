"""Table I of the paper: coverage, steps, connectivity and collision per scenario and
algorithm, with 95% confidence intervals, next to the paper's values.

Every row names the exact checkpoint file it evaluated. A learned algorithm's
checkpoint is the one given, or `DIR/ALGO_SCENARIO.pt` of a checkpoint folder, or
(with neither) the one shipped in the package; a given file or folder that does not
exist is an error, never a silent fallback to the shipped policies.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from ..algorithms import ALGORITHMS
from ..algorithms.encoders import fit_policy_to_env
from ..checkpoints import CheckpointError, checkpoint_label, shipped_checkpoint
from ..envs import CoverageEnv, make_config, scenario_names
from ..evaluation.metrics import aggregate, format_mean_ci, run_episodes
from ..policies.factory import (
    SHIELD_SUFFIX,
    controller_for_name,
    controller_shield,
    controller_variants,
)
from ..shield import ShieldSpec, shielded_env
from ..training import load_trained

__all__ = ["PAPER_TABLE_I", "TABLE_COLUMNS", "Cell", "check_names", "evaluable_algos",
           "evaluate_cell", "find_checkpoints", "learned_algos", "rollout_cell", "write_table"]

# Table I of Ma et al.: (coverage, steps, connectivity, collision)
PAPER_TABLE_I: dict[str, dict[str, tuple[float, float, float, float]]] = {
    "marlsp": {"a": (0.98, 37, 1.0, 0.0), "b": (0.98, 61, 1.0, 0.0), "c": (0.98, 40, 1.0, 0.0),
               "d": (0.94, 73, 1.0, 0.0)},
    "maddpg": {"a": (0.91, 48, 0.91, 0.13), "b": (0.89, 77, 0.85, 0.15), "c": (0.91, 52, 0.87, 0.21),
               "d": (0.82, 79, 0.64, 0.11)},
    "iql": {"a": (0.76, 78, 0.78, 0.12), "b": (0.74, 79, 0.63, 0.17), "c": (0.76, 78, 0.75, 0.21),
            "d": (0.59, 80, 0.52, 0.10)},
    "gradient": {"a": (1.0, 62, 0.0, 0.06), "b": (1.0, 96, 0.0, 0.07), "c": (1.0, 67, 0.0, 0.11),
                 "d": (1.0, 121, 0.0, 0.03)},
}

# Our metric for each Table I column (see metrics.py for why per-episode readings)
TABLE_COLUMNS = {
    "coverage": "coverage_rate",
    "steps": "steps",
    "connectivity": "connectivity_episode",
    "collision": "collision_episode",
}


def learned_algos() -> list[str]:
    """The algorithms evaluated from a checkpoint (the training registry)."""
    return sorted(ALGORITHMS)


def evaluable_algos() -> list[str]:
    """Every name `evaluate_cell` accepts: learned algorithms, then controllers."""
    return learned_algos() + controller_variants()


def check_names(algos: list[str], scenarios: list[str]) -> None:
    """Raise `ValueError` naming any unknown algorithm or scenario and the accepted ones."""
    for what, names, accepted in (("algorithm", algos, evaluable_algos()),
                                  ("scenario", scenarios, scenario_names())):
        unknown = [n for n in names if n not in accepted]
        if unknown:
            raise ValueError(f"unknown {what}(s) {unknown}; accepted: {', '.join(accepted)}")
        if not names:
            raise ValueError(f"no {what} given; accepted: {', '.join(accepted)}")


def find_checkpoints(algos: list[str], scenarios: list[str],
                     checkpoint_dir: str | Path | None = None) -> dict[tuple[str, str], Path | None]:
    """The checkpoint of every learned `(algo, scenario)` cell.

    With `checkpoint_dir`, the file `checkpoint_dir/ALGO_SCENARIO.pt` of every cell;
    without it, the shipped checkpoint (`None` where none is shipped).

    Raises:
        CheckpointError: `checkpoint_dir` is not a folder, or lacks a cell's file (the
            message lists every missing file and the ones the folder holds).
    """
    learned = [a for a in algos if a in learned_algos()]
    if checkpoint_dir is None:
        return {(a, s): shipped_checkpoint(a, s) for a in learned for s in scenarios}
    folder = Path(checkpoint_dir)
    if not folder.is_dir():
        raise CheckpointError(f"--checkpoint-dir {folder} is not a folder")
    found = {(a, s): folder / f"{a}_{s}.pt" for a in learned for s in scenarios}
    missing = [p.name for p in found.values() if not p.is_file()]
    if missing:
        held = sorted(p.name for p in folder.glob("*.pt")) or ["no .pt file"]
        raise CheckpointError(
            f"{folder} lacks {', '.join(missing)} (it holds {', '.join(held)}); pass the "
            "algorithms and scenarios it has, or drop --checkpoint-dir for the shipped ones"
            + ("; a run's checkpoints/ folder holds final.pt: `safe-coverage ship RUN --out "
               "DIR` writes ALGO_SCENARIO.pt into DIR" if {"final.pt", "last.pt"} & set(held)
               else ""))
    return found


@dataclass
class Cell:
    """One Table I cell: an algorithm on a scenario, aggregated over its episodes."""

    algo: str
    scenario: str
    metrics: dict[str, dict[str, float]] | None
    """`aggregate` of the per-episode metrics; `None` when the cell was not evaluated."""
    note: str = ""
    """Why the cell is empty, or the checkpoint's file name."""
    checkpoint: str | None = None
    """The exact checkpoint file evaluated, as given; a shipped one as
    `safe_coverage/checkpoints/NAME.pt`, the same on every machine (`None` for a
    controller or an empty cell)."""
    rollout: TensorDictBase | None = None
    """The `[episodes, T]` rollout (only with `evaluate_cell(..., keep_rollout=True)`)."""
    paper_setting: bool = True
    """Whether the algorithm ran as in the paper, behind the shield exactly when the
    paper's did (IQL trained with `iql_shield` did not); Table I shows the paper's values
    beside a cell only then."""
    config: Any = None
    """The env's CoverageConfig (with the rollout)."""
    per_seed: dict[int, dict[str, dict[str, float]]] | None = None
    """`aggregate` of each evaluation seed's episodes (`evaluate_cell(..., seeds=...)`);
    `metrics` then pools the episodes of every seed."""


def _wall_per_episode(t0: float, episodes: int) -> torch.Tensor:
    """The rollout's wall-clock time per episode (all episodes ran as one batch), as a
    per-episode metric `[episodes]`."""
    return torch.full((episodes,), (time.perf_counter() - t0) / episodes, dtype=torch.float64)


def rollout_cell(
    algo: str,
    scenario: str,
    *,
    episodes: int = 100,
    seed: int = 0,
    checkpoint: str | Path | None = None,
    gradient_max_steps: int = 200,
    device: str = "cpu",
    env_overrides: dict[str, Any] | None = None,
    controller_options: dict[str, dict[str, Any]] | None = None,
) -> tuple[dict[str, torch.Tensor], TensorDictBase, Any]:
    """Run one algorithm on one scenario, all episodes as one batched env.

    A controller (`controller_variants` of `safe_coverage.policies.factory`: `NAME`
    unshielded, `NAME+shield` behind `controller_shield`) runs with the scenario's
    horizon T, except the paper's unshielded gradient row, which runs `gradient_max_steps` (the paper ran it until
    complete); a learned policy runs from `checkpoint` with its training env
    (shielded for MARLSP) and horizon T. Every cell also reports
    `wall_s_per_episode`, the rollout's wall-clock time divided by `episodes`. Seeds are fixed, so the same
    `seed` gives the same PoI layouts for every algorithm. `env_overrides` (e.g.
    `{"poi_layout": "scattered"}`) change the env for out-of-distribution tests; a
    learned policy with an MLP actor needs the observation size it was trained with
    (same N, M, K), a deepsets actor (`actor_encoder="deepsets"`) runs on any M and K
    (`fit_policy_to_env`). `controller_options` maps a controller's name to its keyword
    arguments (`{"lookahead": {"horizon": "episode", "replan_every": 20}}`), for both
    `NAME` and `NAME+shield`.

    Returns:
        `(per-episode metrics, rollout, env config)`.

    Raises:
        ValueError: `algo` or `scenario` is unknown.
        CheckpointError: a learned algorithm without a readable `checkpoint`, a
            checkpoint of another algorithm or scenario, or a policy that cannot read
            the overridden env's observations.
    """
    check_names([algo], [scenario])
    overrides = dict(env_overrides or {})
    if algo not in learned_algos():
        if algo == "gradient":
            overrides.setdefault("max_steps", gradient_max_steps)
        cfg = make_config(scenario, **overrides)
        env = CoverageEnv(cfg, num_envs=episodes, seed=seed, device=device)
        if algo.endswith(SHIELD_SUFFIX):
            env = shielded_env(env, ShieldSpec.from_options(controller_shield(),
                                                            where="controller_shield()"))
        t0 = time.perf_counter()
        metrics, rollout = run_episodes(env, controller_for_name(algo, cfg, scenario, controller_options))
        metrics["wall_s_per_episode"] = _wall_per_episode(t0, episodes)
        return metrics, rollout, cfg
    if checkpoint is None:
        raise CheckpointError(f"{algo} needs a checkpoint (none given for ({scenario}))")
    trained = load_trained(checkpoint, device=device)
    for what, have, want in (("algorithm", trained.config.algo, algo),
                             ("scenario", trained.config.scenario, scenario)):
        if have != want:
            raise CheckpointError(
                f"checkpoint {checkpoint} holds {what} {have!r}, not {want!r} ({algo} on ({scenario}))")
    tr_overrides = {}
    if overrides:
        tr_overrides["env_overrides"] = {**trained.config.env_overrides, **overrides}
    env = trained.make_env(num_envs=episodes, seed=seed, **tr_overrides)
    base = env.base_env if hasattr(env, "base_env") else env
    try:
        fit_policy_to_env(trained.policy, base.config)
    except ValueError as exc:
        raise CheckpointError(f"checkpoint {checkpoint}: {exc}") from None
    t0 = time.perf_counter()
    with torch.no_grad():
        metrics, rollout = run_episodes(env, trained.policy)
    metrics["wall_s_per_episode"] = _wall_per_episode(t0, episodes)
    return metrics, rollout, base.config


def evaluate_cell(algo: str, scenario: str, *, checkpoint: str | Path | None = None,
                  keep_rollout: bool = False, seeds: Sequence[int] | None = None,
                  **kwargs: Any) -> Cell:
    """`rollout_cell` aggregated to a Table I cell (means and 95% CIs).

    A learned algorithm without `checkpoint` uses the shipped one; where none is
    shipped the cell is empty and its note says so. With `keep_rollout` the cell also
    holds the rollout and env config (for pictures; the first seed's). With `seeds`
    (instead of `seed`) the cell runs `episodes` episodes on each seed: `metrics` is the
    pooled mean and 95 % half-width over all of them, `per_seed` each seed's.

    Raises:
        CheckpointError: `checkpoint` is given but missing, unreadable, or made for
            another algorithm or scenario.
    """
    check_names([algo], [scenario])
    if algo in learned_algos() and checkpoint is None:
        checkpoint = shipped_checkpoint(algo, scenario)
        if checkpoint is None:
            return Cell(algo, scenario, None, note=f"no checkpoint shipped for {algo} on ({scenario})")
    per_seed = None
    if seeds is None:
        metrics, rollout, config = rollout_cell(algo, scenario, checkpoint=checkpoint, **kwargs)
    else:
        if "seed" in kwargs:
            raise TypeError("evaluate_cell: pass seed or seeds, not both")
        if not seeds or len(set(seeds)) != len(seeds):
            raise ValueError(f"seeds: distinct evaluation seeds, at least one; got {list(seeds)}")
        runs = [rollout_cell(algo, scenario, checkpoint=checkpoint, seed=int(sd), **kwargs)
                for sd in seeds]
        rollout, config = runs[0][1], runs[0][2]
        metrics = {k: torch.cat([m[k] for m, _, _ in runs]) for k in runs[0][0]}
        per_seed = {int(sd): aggregate(m) for sd, (m, _, _) in zip(seeds, runs)}
    path = str(Path(checkpoint)) if checkpoint is not None else None
    name = algo.removesuffix(SHIELD_SUFFIX)
    options = (kwargs.get("controller_options") or {}).get(name, {}) if path is None else {}
    note = ", ".join(f"{k}={v}" for k, v in options.items())
    paper_setting = True
    if path is not None:
        shipped = shipped_checkpoint(algo, scenario)
        if shipped and Path(path).resolve() == shipped.resolve():
            path = checkpoint_label(shipped)  # named inside the package, on every machine
            note = f"shipped {shipped.name}"
        else:
            note = path
        shielded = ("next", "agents", "action_safe") in rollout.keys(True)
        paper_setting = shielded == ALGORITHMS[algo].uses_shield
        if not paper_setting:
            note += ", behind the shield" if shielded else ", without the shield"
    return Cell(algo, scenario, aggregate(metrics), note=note,
                checkpoint=path, rollout=rollout if keep_rollout else None,
                config=config if keep_rollout else None, paper_setting=paper_setting,
                per_seed=per_seed)


def write_table(cells: list[Cell], out: str | Path, *, meta: dict[str, Any] | None = None,
                paper: bool = True) -> str:
    """Write `table1.md`, `table1.csv` and `table1.json` to `out`; return the Markdown.

    `paper=False` leaves the paper's values out (for environments the paper did not
    report, e.g. other PoI layouts).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    lines = [
        "| scenario | algorithm | coverage | steps | connectivity | collision | paper (cov, steps, conn, coll) | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    for c in cells:
        ref = PAPER_TABLE_I.get(c.algo, {}).get(c.scenario) if paper and c.paper_setting else None
        paper_s = ", ".join(f"{v:g}" for v in ref) if ref else "-"
        if c.metrics is None:
            lines.append(f"| ({c.scenario}) | {c.algo} | - | - | - | - | {paper_s} | {c.note} |")
        else:
            m = c.metrics
            vals = [format_mean_ci(m[TABLE_COLUMNS[k]], 1 if k == "steps" else 2) for k in TABLE_COLUMNS]
            lines.append(f"| ({c.scenario}) | {c.algo} | " + " | ".join(vals) + f" | {paper_s} | {c.note} |")
        row = {"scenario": c.scenario, "algo": c.algo, "checkpoint": c.checkpoint, "note": c.note}
        for k, metric in TABLE_COLUMNS.items():
            row[k] = c.metrics[metric]["mean"] if c.metrics else None
            row[f"{k}_ci95"] = c.metrics[metric]["ci95"] if c.metrics else None
            row[f"paper_{k}"] = ref[list(TABLE_COLUMNS).index(k)] if ref else None
        if c.metrics:
            for extra in ("connectivity_step_rate", "collision_step_rate", "completed",
                          "shield_intervention_rate", "shield_fallback_rate",
                          "wall_s_per_episode"):
                if extra in c.metrics:
                    row[extra] = c.metrics[extra]["mean"]
        for seed, m in (c.per_seed or {}).items():
            for k, metric in TABLE_COLUMNS.items():
                row[f"{k}_seed{seed}"] = m[metric]["mean"]
        rows.append(row)
    md = "\n".join(lines)
    (out / "table1.md").write_text(md + "\n")
    keys = sorted({k for r in rows for k in r})
    with open(out / "table1.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    (out / "table1.json").write_text(json.dumps(
        {"meta": meta or {}, "rows": rows,
         "cells": [{"algo": c.algo, "scenario": c.scenario, "checkpoint": c.checkpoint,
                    "metrics": c.metrics, "note": c.note,
                    **({"per_seed": {str(k): v for k, v in c.per_seed.items()}}
                       if c.per_seed else {})}
                   for c in cells]}, indent=2))
    return md
