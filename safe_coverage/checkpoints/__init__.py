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

__all__ = ["CheckpointError", "checkpoint_label", "shipped_algos", "shipped_checkpoint", "shipped_dir"]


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


def checkpoint_label(path: str | Path) -> str:
    """How outputs name a checkpoint file: a shipped one as
    `safe_coverage/checkpoints/NAME.pt` (the same on every machine and install), any
    other as given (the user's path, as typed)."""
    p = Path(path)
    if p.is_file() and p.resolve().parent == shipped_dir().resolve():
        return f"safe_coverage/checkpoints/{p.name}"
    return str(path)
