"""The README's code example runs as written."""

from __future__ import annotations

import re
from pathlib import Path

import torch


def test_readme_shield_example_runs():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    torch.set_num_threads(1)
    exec(compile(blocks[0], "README.md", "exec"), {})


def test_readme_names_the_ci_test_command():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    after = text.split("<!-- test-command -->", 1)[1]
    cmd = re.search(r"```bash\n(.*?)\n```", after, flags=re.S).group(1)
    assert "pytest" in cmd and "torch==2.13.0" in cmd
