"""What a benchmark writes beside its rows: the command and the machine it ran on."""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

import torch


def write_results(out: str | Path, script: str, argv: list[str] | None,
                  rows: list[dict[str, Any]], **meta: Any) -> Path:
    """Write `{"meta": ..., "rows": rows}` to `out` (folders created) and print its path.

    `meta` holds the command (`python benchmarks/SCRIPT ARGV`), the given fields, the torch
    version and threads, the CPU and the load average at the end (other jobs share the
    cores, so read the timings with it).
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"command": f"python benchmarks/{script} " + " ".join(argv or []), **meta,
            "torch": torch.__version__, "threads": torch.get_num_threads(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "cpu": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average_1_5_15_min_at_end": os.getloadavg()}
    out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    print(f"wrote {out}")
    return out
