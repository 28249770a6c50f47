"""Collection throughput per collector and number of workers: frames/s of the run's env
behind its shield, stepped by the run's exploration policy.

Run (one torch thread in every process):
    OMP_NUM_THREADS=1 python benchmarks/bench_collectors.py               # every cell, 20 s each
    OMP_NUM_THREADS=1 python benchmarks/bench_collectors.py --seconds 10 sync multi_sync:2 ray:2

A cell is ``COLLECTOR[:WORKERS]`` (`TrainConfig.collector` and `num_workers`). Each cell
builds the `Trainer` of MARLSP on scenario (a) with the ``fast`` preset (64 envs,
1024 frames per batch, the DAQP shield), makes its collector and iterates it for
``--seconds`` of wall-clock time, pushing the weights after every batch as the training
loop does but without updates, so the rate is the collection alone. Starting the
workers and the first batch are left out (``start_s`` reports them). Prints a Markdown
table and writes JSON (``--out``); the machine's load average is recorded with each
cell, since other jobs share its cores.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from typing import Any

import torch
from _results import write_results

from safe_coverage.training import Trainer, load_config
from safe_coverage.training.distributed import checked_batches, push_weights

DEFAULT_CELLS = ["sync", "async", "multi_sync:1", "multi_sync:2", "multi_async:1",
                 "multi_async:2", "ray:1", "ray:2"]


def run_cell(cell: str, seconds: float, preset: str) -> dict[str, Any]:
    collector, _, workers = cell.partition(":")
    cfg = load_config(preset, {
        "algo": "marlsp", "scenario": "a", "collector": collector,
        "num_workers": int(workers or 1), "logdir": tempfile.mkdtemp(prefix="bench_coll_"),
        "progress_bar": False, "num_threads": 1, "init_random_frames": 0,
    })
    load = os.getloadavg()[0]
    t0 = time.perf_counter()
    trainer = Trainer(cfg)
    coll = trainer.make_collector(10**12 // cfg.frames_per_batch * cfg.frames_per_batch)
    what = f"collector={cell}"
    frames, batches, t_first, t_end = 0, 0, None, None
    try:
        for batch in checked_batches(coll, what):
            push_weights(coll, what)
            now = time.perf_counter()
            if t_first is None:
                t_first = now
                continue
            frames, batches, t_end = frames + batch.numel(), batches + 1, now
            if now - t_first >= seconds:
                break
    finally:
        coll.shutdown()
    if not batches:
        raise SystemExit(f"cell {cell!r}: no batch after the first in {seconds} s; raise --seconds")
    span = t_end - t_first
    return {"cell": cell, "collector": collector, "workers": cfg.num_workers
            if collector not in ("sync", "async") else 1, "num_envs": cfg.num_envs,
            "frames_per_batch": cfg.frames_per_batch, "shield_backend": cfg.shield_backend,
            "batches": batches, "frames": frames, "span_s": span, "frames_per_s": frames / span,
            "start_s": t_first - t0, "load_average_before": load}


def table(rows: list[dict[str, Any]]) -> str:
    base = next((r["frames_per_s"] for r in rows if r["cell"] == "sync"), None)
    lines = ["| collector | workers | frames/s | vs sync | start (s) | load before |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        ratio = f"{r['frames_per_s'] / base:.2f}" if base else "-"
        lines.append(f"| `{r['collector']}` | {r['workers']} | {r['frames_per_s']:.0f} | {ratio} "
                     f"| {r['start_s']:.0f} | {r['load_average_before']:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cells", nargs="*", default=DEFAULT_CELLS,
                   help="COLLECTOR[:WORKERS] (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=20.0, help="collection time per cell")
    p.add_argument("--preset", default="fast")
    p.add_argument("--out", default="benchmarks/results/bench_collectors.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for cell in args.cells:
        rows.append(run_cell(cell, args.seconds, args.preset))
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    print(table(rows))
    write_results(args.out, "bench_collectors.py", argv, rows, seconds=args.seconds,
                  preset=args.preset)
    return rows


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
