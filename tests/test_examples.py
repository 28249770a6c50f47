"""Every tutorial script runs in smoke mode, asserts what it claims, and is in the docs.

Each example is run as a subprocess (as a user would run it) with ``--smoke`` and its
pictures redirected to a temporary folder, so the committed ``docs/img/`` pictures are
never overwritten by a small-budget run.
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
TUTORIALS = ROOT / "docs" / "tutorials"
NAMES = sorted(p.stem for p in EXAMPLES.glob("*.py"))
NEEDS = {"vmas_navigation_shield": "vmas"}
SNIPPET = re.compile(r'^--8<-- "examples/([\w-]+)\.py"$', re.MULTILINE)
IMAGE = re.compile(r"\]\(\.\./img/([\w.-]+\.png)\)")


def _command(name: str, tmp_path: Path) -> list[str]:
    cmd = [sys.executable, str(EXAMPLES / f"{name}.py"), "--smoke"]
    if name == "train_and_evaluate":
        return [*cmd, "--logdir", str(tmp_path / "runs")]
    if name == "compare_backends":
        return cmd
    return [*cmd, "--out", str(tmp_path / "img")]


def test_the_expected_examples_exist():
    assert NAMES == [
        "compare_backends",
        "custom_constraint",
        "quickstart",
        "shield_on_env",
        "train_and_evaluate",
        "vmas_navigation_shield",
    ]


@pytest.mark.parametrize("name", NAMES)
def test_example_runs_in_smoke_mode(name, tmp_path):
    module = NEEDS.get(name)
    if module and importlib.util.find_spec(module) is None:
        pytest.skip(f"{name} needs {module!r} (pip install -e '.[vmas]')")
    env = {**os.environ, "SAFE_COVERAGE_SMOKE": "1", "MPLBACKEND": "Agg", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(
        _command(name, tmp_path),
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"{name} failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-4000:]}"
    page = (TUTORIALS / f"{name}.md").read_text()
    for picture in IMAGE.findall(page):  # every picture its page shows, it wrote
        assert (tmp_path / "img" / picture).is_file(), f"{name} did not write {picture}"


@pytest.mark.parametrize("name", NAMES)
def test_example_is_a_tutorial_page(name):
    """The page includes the script itself (so they cannot drift) and is in the nav."""
    page = TUTORIALS / f"{name}.md"
    assert page.is_file(), f"examples/{name}.py has no docs/tutorials/{name}.md"
    text = page.read_text()
    assert SNIPPET.findall(text) == [name], f"{page} must include examples/{name}.py once"
    for picture in IMAGE.findall(text):
        assert (ROOT / "docs" / "img" / picture).is_file(), f"docs/img/{picture} is missing"
        assert picture in (EXAMPLES / f"{name}.py").read_text(), (
            f"{picture} is shown on {page.name} but not written by examples/{name}.py"
        )
    nav = yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"]
    assert f"tutorials/{name}.md" in str(nav), f"tutorials/{name}.md is not in mkdocs.yml's nav"


def test_every_tutorial_page_includes_an_existing_example():
    for page in TUTORIALS.glob("*.md"):
        for name in SNIPPET.findall(page.read_text()):
            assert (EXAMPLES / f"{name}.py").is_file(), f"{page.name} includes a missing example"


@pytest.mark.parametrize("name", NAMES)
def test_an_example_run_leaves_the_pages_pictures_alone(name):
    """By default a script writes outside `docs/` (a smoke run must not replace the
    full-budget picture a page shows); `--out docs/img` regenerates them on purpose."""
    text = (EXAMPLES / f"{name}.py").read_text()
    for default in re.findall(r'add_argument\(\s*"--(?:out|logdir)",\s*default=([^,)]+)', text):
        assert "docs" not in default, f"examples/{name}.py writes to {default} by default"


@pytest.mark.parametrize("name", NAMES)
def test_example_has_a_docstring_and_a_smoke_switch(name):
    text = (EXAMPLES / f"{name}.py").read_text()
    assert text.startswith('"""'), f"examples/{name}.py must open with a docstring"
    assert "from __future__ import annotations" in text
    assert '"--smoke"' in text and "SAFE_COVERAGE_SMOKE" in text
    assert re.search(r"^\s*assert ", text, re.MULTILINE), f"examples/{name}.py asserts nothing"
