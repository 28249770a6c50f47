"""The examples in the package's docstrings run and print what they show.

Every module of `safe_coverage` is imported and its `>>>` examples are run with
`doctest` (ellipsis and whitespace-normalised comparison; `# doctest: +SKIP` marks the
ones that train or need a machine a test run lacks). A docstring example that drifts
from the code fails here, not in a user's session.
"""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest
import torch

import safe_coverage

MODULES = sorted(m.name for m in pkgutil.walk_packages(safe_coverage.__path__, "safe_coverage.")
                 if not m.name.endswith("__main__"))


def test_the_package_has_docstring_examples():
    finder = doctest.DocTestFinder()
    examples = sum(len(t.examples) for name in MODULES
                   for t in finder.find(importlib.import_module(name)))
    assert examples >= 100


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # an example that writes files writes them here
    torch.set_num_threads(1)
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE,
                             report=True, verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples of {name} failed"
