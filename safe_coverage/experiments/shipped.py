"""`ship`: a run's checkpoint made shippable, and the shipped policies re-evaluated.

A shipped policy is a slim checkpoint (config + policy weights, see
`safe_coverage.training.checkpoint.slim_checkpoint`) named `ALGO_SCENARIO.pt`, with a
JSON file beside it that records how it was made: the command, seed, commit, frames,
wall time and an evaluation. Paths in that record are relative to the run folder, so
a shipped file says nothing about the machine that trained it. Where the shipped
policies are is `safe_coverage.checkpoints`' (`shipped_dir`, `shipped_checkpoint`,
re-exported by `safe_coverage.experiments`).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

from ..training import load_checkpoint, save_checkpoint
from ..training.checkpoint import CheckpointError, slim_checkpoint
from .table import TABLE_COLUMNS, evaluate_cell

__all__ = ["reevaluate_shipped", "ship_run"]


def ship_run(
    run: str | Path,
    out: str | Path,
    *,
    checkpoint: str = "final.pt",
    name: str | None = None,
    episodes: int = 100,
    seed: int = 0,
    note: str = "",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Slim `run/checkpoints/<checkpoint>` into `out/NAME.pt` and write `out/NAME.json`.

    The JSON holds the run's command (from its `summary.json`), seed, scenario,
    algorithm, training commit, frames, updates, wall time, the source checkpoint
    relative to the run folder (`RUN_NAME/checkpoints/final.pt`), `note`, the full
    training config and the Table I columns of an `episodes`-episode evaluation.

    Args:
        run: the run folder (`--logdir` of `safe-coverage train`).
        out: the folder to write to (created).
        checkpoint: `final.pt` or `last.pt`.
        name: file stem (default `ALGO_SCENARIO`).
        episodes: evaluation episodes recorded in the JSON.
        seed: seed of the evaluation.
        note: free text stored with the provenance.
        overwrite: replace a `NAME.pt` / `NAME.json` already in `out` (else refused).

    Returns:
        The provenance written to the JSON file.

    Raises:
        CheckpointError: the run folder has no such checkpoint.
        FileExistsError: `out` already holds `NAME.pt` or `NAME.json` and not `overwrite`.
    """
    run = Path(run)
    src = run / "checkpoints" / checkpoint
    if not src.is_file():
        raise CheckpointError(
            f"no checkpoint {src}; a run folder holds checkpoints/last.pt and checkpoints/final.pt")
    here = str(run.resolve())

    def local(text: str) -> str:  # this machine's path of the run folder -> its name
        return text.replace(here, run.resolve().name)

    data = load_checkpoint(src)
    cfg = {**data["config"], "logdir": local(str(data["config"]["logdir"]))}
    name = name or f"{cfg['algo']}_{cfg['scenario']}"
    summary_file = run / "summary.json"
    summary = json.loads(summary_file.read_text()) if summary_file.is_file() else {}
    out = Path(out)
    taken = [p for p in (out / f"{name}.pt", out / f"{name}.json") if p.exists()]
    if taken and not overwrite:
        raise FileExistsError(f"{taken[0]} already exists; replace it with overwrite=True "
                              "(--overwrite), or choose another name or folder")
    provenance: dict[str, Any] = {
        "checkpoint": f"{name}.pt",
        "command": local(summary.get("command", "unknown (no summary.json in the run folder)")),
        "seed": cfg["seed"], "scenario": cfg["scenario"], "algo": cfg["algo"],
        "git_commit_of_training_code": data.get("git_commit", "unknown"),
        "frames": data["counters"]["frames"], "updates": data["counters"]["updates"],
        "wall_time_s": summary.get("wall_time_s"),
        "source": f"{run.resolve().name}/checkpoints/{checkpoint}", "note": note,
    }
    dst = slim_checkpoint(src, out / f"{name}.pt", **provenance)
    slim = load_checkpoint(dst)  # the slim copy keeps the run's config: without this machine's paths
    slim["config"] = cfg
    save_checkpoint(dst, {k: v for k, v in slim.items() if k not in ("format", "version")})
    provenance["config"] = cfg
    provenance[_eval_key(episodes, seed)] = _evaluation(dst, cfg, episodes, seed)
    (out / f"{name}.json").write_text(json.dumps(provenance, indent=2) + "\n")
    return provenance


def _eval_key(episodes: int, seed: int) -> str:
    """The key of a shipped JSON's evaluation record (parsed back by `_EVAL_KEY`)."""
    return f"eval_{episodes}_episodes_seed{seed}"


_EVAL_KEY = re.compile(r"^eval_(\d+)_episodes_seed(\d+)$")


def _evaluation(checkpoint: Path, cfg: dict[str, Any], episodes: int, seed: int) -> Any:
    """The Table I columns of `episodes` episodes of `seed` (`evaluate_cell`)."""
    cell = evaluate_cell(cfg["algo"], cfg["scenario"], episodes=episodes, seed=seed,
                         checkpoint=checkpoint)
    return {k: cell.metrics[m] for k, m in TABLE_COLUMNS.items()} if cell.metrics else cell.note


def reevaluate_shipped(checkpoint: str | Path, *, write: bool = False) -> dict[str, Any]:
    """Re-run every evaluation recorded in a shipped checkpoint's JSON with this code.

    Each `eval_{episodes}_episodes_seed{seed}` record is evaluated again as `ship_run`
    made it. With `write=True` the records that differ are replaced in the JSON (every
    other field kept); the training provenance is not touched.

    Returns:
        `{record key: {"recorded": ..., "now": ..., "same": bool}}`.

    Raises:
        CheckpointError: no checkpoint, or no JSON with an evaluation record beside it.
    """
    path = Path(checkpoint)
    meta = path.with_suffix(".json")
    if not path.is_file() or not meta.is_file():
        raise CheckpointError(f"{path}: a shipped checkpoint needs its .pt and .json files")
    record = json.loads(meta.read_text())
    keys = [k for k in record if _EVAL_KEY.match(k)]
    if not keys:
        raise CheckpointError(f"{meta}: no eval_EPISODES_episodes_seedSEED record")
    cfg = load_checkpoint(path)["config"]
    report: dict[str, Any] = {}
    for key in keys:
        episodes, seed = map(int, _EVAL_KEY.match(key).groups())
        now = _evaluation(path, cfg, episodes, seed)
        report[key] = {"recorded": record[key], "now": now, "same": now == record[key]}
        record[key] = now
    if write and not all(r["same"] for r in report.values()):
        meta.write_text(json.dumps(record, indent=2) + "\n")
    return report
