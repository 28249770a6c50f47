"""The API reference documents every public name: each name a package exports in
`__all__` is rendered by some `::: ...` block of `docs/api/*.md` (the object itself, or a
module block that lists it in `members`, or a module block without a `members` option,
which renders every public member)."""

from __future__ import annotations

import importlib
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ["safe_coverage", "safe_coverage.envs", "safe_coverage.shield",
            "safe_coverage.shield.constraints", "safe_coverage.shield.backends",
            "safe_coverage.policies", "safe_coverage.algorithms", "safe_coverage.training",
            "safe_coverage.evaluation", "safe_coverage.experiments", "safe_coverage.deploy",
            "safe_coverage.viz", "safe_coverage.checkpoints"]


def _resolve(path: str):
    try:
        return importlib.import_module(path)
    except ImportError:
        module, _, name = path.rpartition(".")
        return getattr(_resolve(module), name)


def documented() -> set[int]:
    """`id` of every object some `:::` block of the API pages renders."""
    seen: set[int] = set()
    for page in sorted((ROOT / "docs" / "api").glob("*.md")):
        lines = page.read_text().splitlines()
        for i, line in enumerate(lines):
            m = re.match(r"^::: ([\w.]+)\s*$", line)
            if not m:
                continue
            obj = _resolve(m.group(1))
            seen.add(id(obj))
            members = None
            for opt in lines[i + 1:i + 8]:
                if opt.startswith(":::") or not opt.startswith(" "):
                    break
                mm = re.match(r"^\s+members:\s*(.*)$", opt)
                if mm:
                    members = mm.group(1).strip()
            if not isinstance(obj, type(importlib)):
                continue
            if members is None:  # a module block renders every public member
                names = getattr(obj, "__all__", [n for n in vars(obj) if not n.startswith("_")])
            elif members.startswith("["):
                names = [n.strip() for n in members.strip("[]").split(",") if n.strip()]
            else:
                names = []
            seen.update(id(getattr(obj, n)) for n in names if hasattr(obj, n))
    return seen


DOCUMENTED = documented()


@pytest.mark.parametrize("package", PACKAGES)
def test_every_exported_name_is_on_an_api_page(package):
    module = importlib.import_module(package)
    missing = [n for n in getattr(module, "__all__", []) if id(getattr(module, n)) not in DOCUMENTED]
    assert not missing, f"{package}.__all__ names not rendered by docs/api/*.md: {missing}"
