"""Experiments above training: Table I of the paper and the policies shipped in the package.

This floor imports `safe_coverage.training` (it loads checkpoints) and
`safe_coverage.evaluation` (it computes the metrics); neither imports it.
"""

from __future__ import annotations

from ..checkpoints import shipped_checkpoint, shipped_dir
from .shipped import reevaluate_shipped, ship_run
from .table import (
    PAPER_TABLE_I,
    TABLE_COLUMNS,
    Cell,
    check_names,
    evaluable_algos,
    evaluate_cell,
    find_checkpoints,
    learned_algos,
    rollout_cell,
    write_table,
)

__all__ = [
    "Cell",
    "PAPER_TABLE_I",
    "TABLE_COLUMNS",
    "check_names",
    "evaluable_algos",
    "evaluate_cell",
    "find_checkpoints",
    "learned_algos",
    "rollout_cell",
    "reevaluate_shipped",
    "ship_run",
    "shipped_checkpoint",
    "shipped_dir",
    "write_table",
]
