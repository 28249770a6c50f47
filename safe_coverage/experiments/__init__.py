"""Experiments above training: Table I of the paper and the policies shipped in the package.

This floor imports `safe_coverage.training` (it loads checkpoints) and
`safe_coverage.evaluation` (it computes the metrics); neither imports it.
"""

from __future__ import annotations

from .shipped import eval_key, reevaluate_shipped, ship_run, shipped_checkpoint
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
    "eval_key",
    "reevaluate_shipped",
    "ship_run",
    "shipped_checkpoint",
    "write_table",
]
