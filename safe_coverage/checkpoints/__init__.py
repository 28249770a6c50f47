"""The policies shipped in the package: slim checkpoints named `ALGO_SCENARIO.pt`, each
with a JSON file beside it that records how it was made
(`safe_coverage.experiments.ship_run` writes both).

This module knows where they are and what a checkpoint that cannot be used raises; it
imports nothing of the package, so every floor (the lookahead planner's candidates, the
trainer, the Table I runner) can ask it.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["CheckpointError", "shipped_algos", "shipped_checkpoint", "shipped_dir"]


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: corrupt, not ours, or for another run."""


def shipped_dir() -> Path:
    """The package's folder of shipped policies (`ALGO_SCENARIO.pt` with its JSON)."""
    return Path(str(resources.files("safe_coverage") / "checkpoints"))


def shipped_checkpoint(algo: str, scenario: str) -> Path | None:
    """The checkpoint shipped in the package for `algo` on `scenario`, if any."""
    f = shipped_dir() / f"{algo}_{scenario}.pt"
    return f if f.is_file() else None


def shipped_algos() -> list[str]:
    """The algorithms with a checkpoint shipped for at least one scenario, sorted."""
    return sorted({p.stem.rsplit("_", 1)[0] for p in shipped_dir().glob("*_*.pt")})
