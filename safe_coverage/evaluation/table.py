"""Table I of the paper: coverage, steps, connectivity and collision per scenario and
algorithm, with 95% confidence intervals, next to the paper's values."""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

from ..envs import CoverageEnv, make_config
from ..policies import GradientCoveragePolicy
from .metrics import aggregate, run_episodes

__all__ = ["PAPER_TABLE_I", "TABLE_COLUMNS", "evaluate_cell", "rollout_cell", "write_table",
           "shipped_checkpoint"]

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


def shipped_checkpoint(algo: str, scenario: str) -> Path | None:
    """The checkpoint shipped in the package for ``algo`` on ``scenario``, if any."""
    f = resources.files("safe_coverage") / "checkpoints" / f"{algo}_{scenario}.pt"
    return Path(str(f)) if f.is_file() else None


@dataclass
class Cell:
    algo: str
    scenario: str
    metrics: dict[str, dict[str, float]] | None
    note: str = ""
    rollout: TensorDictBase | None = None
    """The ``[episodes, T]`` rollout (only with ``evaluate_cell(..., keep_rollout=True)``)."""
    config: Any = None
    """The env's CoverageConfig (with the rollout)."""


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
) -> tuple[dict[str, torch.Tensor], TensorDictBase, Any] | str:
    """Run one algorithm on one scenario, all episodes as one batched env.

    Returns ``(per-episode metrics, rollout, env config)``, or a string saying why the
    cell cannot be evaluated (no checkpoint). The gradient law runs with a
    ``gradient_max_steps`` horizon (the paper ran it until complete); learned policies
    run with their training env (shielded for MARLSP) and horizon T. Seeds are fixed, so
    the same ``seed`` gives the same PoI layouts for every algorithm. ``env_overrides``
    (e.g. ``{"poi_layout": "scattered"}``) change the env for out-of-distribution tests;
    a learned policy needs the observation size it was trained with (same N, M, K).
    """
    overrides = dict(env_overrides or {})
    if algo == "gradient":
        cfg = make_config(scenario, max_steps=gradient_max_steps, **overrides)
        env = CoverageEnv(cfg, num_envs=episodes, seed=seed, device=device)
        metrics, rollout = run_episodes(env, GradientCoveragePolicy(cfg))
        return metrics, rollout, cfg
    from ..training import load_trained

    path = Path(checkpoint) if checkpoint else shipped_checkpoint(algo, scenario)
    if path is None or not path.is_file():
        return f"no checkpoint for {algo} on ({scenario})"
    trained = load_trained(path, device=device)
    if trained.config.scenario != scenario:
        return f"{path.name} was trained on ({trained.config.scenario}), not ({scenario})"
    tr_overrides = {}
    if overrides:
        tr_overrides["env_overrides"] = {**trained.config.env_overrides, **overrides}
    env = trained.make_env(num_envs=episodes, seed=seed, **tr_overrides)
    with torch.no_grad():
        metrics, rollout = run_episodes(env, trained.policy)
    base = env.base_env if hasattr(env, "base_env") else env
    return metrics, rollout, base.config


def evaluate_cell(algo: str, scenario: str, *, keep_rollout: bool = False, **kwargs: Any) -> Cell:
    """:func:`rollout_cell` aggregated to a Table I cell (means and 95% CIs); with
    ``keep_rollout`` the cell also holds the rollout and env config (for pictures)."""
    if algo != "gradient" and not kwargs.get("checkpoint"):
        kwargs["checkpoint"] = shipped_checkpoint(algo, scenario)
    out = rollout_cell(algo, scenario, **kwargs)
    if isinstance(out, str):
        return Cell(algo, scenario, None, note=out)
    metrics, rollout, config = out
    ck = kwargs.get("checkpoint")
    return Cell(algo, scenario, aggregate(metrics), note=Path(ck).name if ck else "",
                rollout=rollout if keep_rollout else None, config=config if keep_rollout else None)


def _fmt(agg: dict[str, float], integer: bool = False) -> str:
    if integer:
        return f"{agg['mean']:.1f} ± {agg['ci95']:.1f}"
    return f"{agg['mean']:.2f} ± {agg['ci95']:.2f}"


def write_table(cells: list[Cell], out: str | Path, *, meta: dict[str, Any] | None = None,
                paper: bool = True) -> str:
    """Write ``table1.md``, ``table1.csv`` and ``table1.json`` to ``out``; return the Markdown.

    ``paper=False`` leaves the paper's values out (for environments the paper did not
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
        ref = PAPER_TABLE_I.get(c.algo, {}).get(c.scenario) if paper else None
        paper_s = ", ".join(f"{v:g}" for v in ref) if ref else "-"
        if c.metrics is None:
            lines.append(f"| ({c.scenario}) | {c.algo} | - | - | - | - | {paper_s} | {c.note} |")
        else:
            m = c.metrics
            vals = [_fmt(m[TABLE_COLUMNS[k]], integer=(k == "steps")) for k in TABLE_COLUMNS]
            lines.append(f"| ({c.scenario}) | {c.algo} | " + " | ".join(vals) + f" | {paper_s} | {c.note} |")
        row = {"scenario": c.scenario, "algo": c.algo, "note": c.note}
        for k, metric in TABLE_COLUMNS.items():
            row[k] = c.metrics[metric]["mean"] if c.metrics else None
            row[f"{k}_ci95"] = c.metrics[metric]["ci95"] if c.metrics else None
            row[f"paper_{k}"] = ref[list(TABLE_COLUMNS).index(k)] if ref else None
        if c.metrics:
            for extra in ("connectivity_step_rate", "collision_step_rate", "completed",
                          "shield_intervention_rate", "shield_fallback_rate"):
                if extra in c.metrics:
                    row[extra] = c.metrics[extra]["mean"]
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
         "cells": [{"algo": c.algo, "scenario": c.scenario, "metrics": c.metrics, "note": c.note}
                   for c in cells]}, indent=2))
    return md
