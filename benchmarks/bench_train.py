"""Training throughput per algorithm and preset: where the time goes, frames/s, updates/s.

Run (one torch thread; each cell trains for ``--seconds`` of wall-clock time):
    OMP_NUM_THREADS=1 python benchmarks/bench_train.py                   # marlsp:fast, mappo:ppo
    OMP_NUM_THREADS=1 python benchmarks/bench_train.py --seconds 30 \
        marlsp:fast marlsp:fast:collector=async mappo:ppo:num_envs=512,frames_per_batch=40960

A cell is ``ALGO:PRESET[:KEY=VALUE,KEY=VALUE]`` (``TrainConfig`` overrides; the
``--set`` grammar of the CLI). Each cell runs the real `Trainer` loop on scenario (a)
with ``time_budget_s = --seconds``, no evaluation and no checkpoints until the budget ends
and no random warm-up (``init_random_frames = 0``: every iteration updates, as after the
warm-up of a real run), and splits every iteration's wall-clock time into

- ``collect``: waiting for the collector's batch (env + shield steps and the policy's
  forward passes; with ``collector=async`` only the part not hidden behind the updates),
- ``process``: ``process_batch`` (n-step transitions, GAE, ...) and storing the samples,
- ``update``: the gradient steps.

The first iteration (env reset, kernel compilation) is left out of the
rates. Besides wall-clock rates it reports this process's CPU time (``time.process_time``:
frames per CPU second, CPU ms per update, and the CPU share = CPU time / wall time), which
other jobs on a shared machine do not inflate; with ``collector=async`` the worker's CPU
time is not included. Prints a Markdown table and writes JSON (``--out``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from typing import Any

import torch
from _results import write_results

from safe_coverage.algorithms import get_algorithm
from safe_coverage.training import Trainer, load_config, parse_override_items

DEFAULT_CELLS = ["marlsp:fast", "mappo:ppo"]


def parse_cell(cell: str) -> tuple[str, str, dict[str, Any]]:
    """``"mappo:ppo:num_envs=512,minibatch_size=4096"`` -> ``("mappo", "ppo", {...})``."""
    parts = cell.split(":", 2)
    if len(parts) < 2:
        raise SystemExit(f"cell {cell!r} must look like ALGO:PRESET[:KEY=VALUE,...]")
    items = parts[2].split(",") if len(parts) == 3 and parts[2] else []
    return parts[0], parts[1], parse_override_items(items)


def run_cell(cell: str, seconds: float, scenario: str, seed: int) -> dict[str, Any]:
    algo, preset, overrides = parse_cell(cell)
    logdir = tempfile.mkdtemp(prefix="bench_train_")
    cfg = load_config(preset, {
        **overrides, "algo": algo, "scenario": scenario, "seed": seed, "logdir": logdir,
        "time_budget_s": seconds, "total_frames": 10**9, "eval_every_frames": 10**9,
        "checkpoint_every_frames": 10**9, "eval_episodes": 2, "progress_bar": False,
        "num_threads": 1,
        # no random warm-up in a cell (an on-policy algorithm has none to switch off)
        **({} if get_algorithm(algo).on_policy() else {"init_random_frames": 0}),
    })
    trainer = Trainer(cfg)
    marks: list[dict[str, float]] = []
    process, update = trainer.process_batch, trainer.update

    def timed_process(batch):
        t = time.perf_counter()
        marks.append({"arrive": t, "arrive_cpu": time.process_time(), "frames": batch.numel(),
                      "updates": 0.0, "update_s": 0.0, "update_cpu_s": 0.0})
        out = process(batch)
        marks[-1]["process_s"] = time.perf_counter() - t  # storing is added below
        return out

    def timed_update():
        t, c = time.perf_counter(), time.process_time()
        before = trainer.counters["updates"]
        out = update()
        marks[-1]["update_s"] = time.perf_counter() - t
        marks[-1]["update_cpu_s"] = time.process_time() - c
        marks[-1]["updates"] = trainer.counters["updates"] - before
        return out

    def step_end() -> None:
        now = time.perf_counter()
        m = marks[-1]
        m["iteration_end"], m["iteration_end_cpu"] = now, time.process_time()
        m["process_s"] = now - m["arrive"] - m["update_s"]  # process + store + bookkeeping

    make_collector = trainer.make_collector

    def timed_collector(total_frames: int):
        collector = make_collector(total_frames)
        sync_weights = collector.update_policy_weights_

        def update_weights(*a, **kw):  # called once per iteration, after the update
            out = sync_weights(*a, **kw)
            step_end()
            return out

        collector.update_policy_weights_ = update_weights
        return collector

    trainer.process_batch, trainer.update = timed_process, timed_update
    trainer.make_collector = timed_collector
    t0 = time.perf_counter()
    trainer.train()
    wall = time.perf_counter() - t0
    steady = marks[1:]
    if not steady:
        raise SystemExit(f"cell {cell!r}: fewer than two iterations in {seconds} s; raise --seconds")
    span = steady[-1]["iteration_end"] - marks[0]["iteration_end"]
    collect = sum(m["arrive"] - p["iteration_end"] for p, m in zip(marks, steady))
    proc = sum(m["process_s"] for m in steady)
    upd = sum(m["update_s"] for m in steady)
    frames = sum(m["frames"] for m in steady)
    updates = sum(m["updates"] for m in steady)
    # CPU time of this process: robust to other jobs on the machine (with collector=async
    # the worker's collection is not in it)
    cpu = steady[-1]["iteration_end_cpu"] - marks[0]["iteration_end_cpu"]
    collect_cpu = sum(m["arrive_cpu"] - p["iteration_end_cpu"] for p, m in zip(marks, steady))
    upd_cpu = sum(m["update_cpu_s"] for m in steady)
    return {
        "cell": cell, "algo": algo, "preset": preset, "overrides": overrides,
        "num_envs": cfg.num_envs, "frames_per_batch": cfg.frames_per_batch,
        "collector": cfg.collector, "shield_backend": cfg.shield_backend,
        "iterations": len(steady), "frames": frames, "updates": updates, "span_s": span,
        "first_iteration_s": marks[0]["iteration_end"] - t0, "wall_s": wall,
        "collect_s": collect, "process_s": proc, "update_s": upd,
        "collect_frac": collect / span, "process_frac": proc / span, "update_frac": upd / span,
        "frames_per_s": frames / span, "updates_per_s": updates / span,
        "ms_per_update": 1e3 * upd / max(updates, 1),
        "cpu_s": cpu, "collect_cpu_s": collect_cpu, "update_cpu_s": upd_cpu,
        "frames_per_cpu_s": frames / cpu, "cpu_ms_per_update": 1e3 * upd_cpu / max(updates, 1),
        "cpu_share": cpu / span,
    }


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| cell | envs | frames/batch | frames/s | updates/s | ms/update | collect | process | update "
             "| frames/CPU-s | CPU ms/update | CPU share |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(
            f"| `{r['cell']}` | {r['num_envs']} | {r['frames_per_batch']} | {r['frames_per_s']:.0f} | "
            f"{r['updates_per_s']:.1f} | {r['ms_per_update']:.1f} | {100 * r['collect_frac']:.0f} % | "
            f"{100 * r['process_frac']:.0f} % | {100 * r['update_frac']:.0f} % | "
            f"{r['frames_per_cpu_s']:.0f} | {r['cpu_ms_per_update']:.1f} | {r['cpu_share']:.2f} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict[str, Any]]:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("cells", nargs="*", default=DEFAULT_CELLS,
                   help="ALGO:PRESET[:KEY=VALUE,...] (default: %(default)s)")
    p.add_argument("--seconds", type=float, default=60.0, help="training time per cell")
    p.add_argument("--scenario", default="a")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/bench_train.json")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    rows = []
    for cell in args.cells:
        load = os.getloadavg()[0]
        rows.append(run_cell(cell, args.seconds, args.scenario, args.seed))
        rows[-1]["load_average_before"] = load  # other jobs on the machine share its cores
        print(table(rows[-1:]).splitlines()[-1], flush=True)
    md = table(rows)
    print(md)
    write_results(args.out, "bench_train.py", argv, rows, seconds=args.seconds,
                  scenario=args.scenario)
    return rows


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
