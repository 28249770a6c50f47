"""Atomic, `weights_only`-loadable checkpoints with clear errors."""

from __future__ import annotations

import os
import random
import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..checkpoints import CheckpointError

__all__ = ["save_checkpoint", "load_checkpoint", "slim_checkpoint", "CheckpointError", "rng_state",
           "set_rng_state", "git_commit", "FORMAT"]

FORMAT = "safe-coverage-checkpoint"
VERSION = 1


def _git(cwd: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", *args], capture_output=True, text=True, cwd=cwd, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def project_commit(package_dir: str | Path) -> str | None:
    """The commit of safe-coverage's own checkout holding `package_dir`, else `None`.

    `package_dir` belongs to a checkout of the project when its parent holds the
    project's `pyproject.toml` and that folder is the top of a git work tree
    (`git rev-parse --show-toplevel`). A package installed into some other repository
    (a virtual environment inside a user's project) is not: that repository's commit
    says nothing about this code.
    """
    root = Path(package_dir).resolve().parent
    pyproject = root / "pyproject.toml"
    if not pyproject.is_file() or 'name = "safe-coverage"' not in pyproject.read_text():
        return None
    top = _git(root, "rev-parse", "--show-toplevel")
    if top is None or Path(top).resolve() != root:
        return None
    return _git(root, "rev-parse", "HEAD")


def git_commit() -> str:
    """The commit of the code that runs: safe-coverage's checkout, or for an installed
    package `"unknown (safe-coverage VERSION)"`."""
    commit = project_commit(Path(__file__).resolve().parents[1])
    if commit:
        return commit
    from .. import __version__

    return f"unknown (safe-coverage {__version__})"


def rng_state() -> dict[str, Any]:
    """torch, numpy and python RNG states as weights_only-safe objects."""
    np_state = np.random.get_state()
    return {
        "torch": torch.get_rng_state(),
        "numpy": [np_state[0], torch.from_numpy(np_state[1].astype(np.int64)), int(np_state[2]),
                  int(np_state[3]), float(np_state[4])],
        "python": random.getstate(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    torch.set_rng_state(state["torch"])
    name, keys, pos, has_gauss, cached = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, cached))
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))


def save_checkpoint(path: str | Path, payload: dict[str, Any]) -> Path:
    """Write `payload` atomically (temporary file in the same folder, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format": FORMAT, "version": VERSION, **payload}
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; checkpoints are shared files
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_checkpoint(path: str | Path, *, expect: dict[str, Any] | None = None) -> dict[str, Any]:
    """Load a checkpoint with `torch.load(weights_only=True)`.

    Args:
        path: the checkpoint file.
        expect: keys of the stored `config` that must match (e.g. `algo`, `scenario`).

    Raises:
        CheckpointError: missing, unreadable/corrupt, not a safe-coverage checkpoint, or
            a mismatch with `expect` (the message names the field and both values).
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        # torch's own message runs to a page of weights_only advice: name the failure only
        raise CheckpointError(f"checkpoint {path} is corrupt or unreadable (torch.load raised "
                              f"{type(exc).__name__}; --debug shows its message)") from exc
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a safe-coverage checkpoint")
    if data.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {data.get('version')} != {VERSION}")
    for key, want in (expect or {}).items():
        have = data.get("config", {}).get(key)
        if have != want:
            raise CheckpointError(
                f"checkpoint {path} was made with {key}={have!r}, but this run has {key}={want!r}"
            )
    return data


def slim_checkpoint(src: str | Path, dst: str | Path, **provenance: Any) -> Path:
    """Copy the deployable part of a training checkpoint (config + policy weights).

    Drops the critic, target networks, optimisers and RNG states, so a shipped policy
    is small; `provenance` (command, seed, commit, metrics, ...) is stored with it.
    The result loads with `load_checkpoint` and
    `load_trained`.
    """
    data = load_checkpoint(src)
    slim = {k: data[k] for k in ("config", "env_config", "algo", "policy", "counters", "git_commit")
            if k in data}
    slim["provenance"] = provenance
    return save_checkpoint(dst, slim)
