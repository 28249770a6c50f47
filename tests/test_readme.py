"""The README names the CI test command (its code blocks run in tests/test_docs.py)."""

from __future__ import annotations

import re
from pathlib import Path


def test_readme_names_the_ci_test_command():
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    after = text.split("<!-- test-command -->", 1)[1]
    cmd = re.search(r"```bash\n(.*?)\n```", after, flags=re.S).group(1)
    assert "pytest" in cmd and "torch==2.13.0" in cmd
