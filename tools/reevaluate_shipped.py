"""Re-run the evaluations recorded beside the shipped checkpoints with this checkout's code.

Every shipped policy (`safe_coverage/checkpoints/ALGO_SCENARIO.pt`) has a JSON file
with one or more `eval_{episodes}_episodes_seed{seed}` records, written by
`safe-coverage ship`. A change that moves rollouts (the shield, the env, a policy)
makes those records describe older code; this tool evaluates each record again
(`safe_coverage.experiments.reevaluate_shipped`), prints a line per record and, with
`--write`, replaces the records that changed (the training provenance stays).

Examples:
    OMP_NUM_THREADS=1 python tools/reevaluate_shipped.py                 # check all
    OMP_NUM_THREADS=1 python tools/reevaluate_shipped.py cem_b selector_a --write
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

from safe_coverage.experiments import reevaluate_shipped, shipped_dir
from safe_coverage.training.checkpoint import CheckpointError


def _coverage(record) -> str:
    return f"{record['coverage']['mean']:.4f}" if isinstance(record, dict) else str(record)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("names", nargs="*", help="ALGO_SCENARIO stems (default: every shipped one)")
    p.add_argument("--write", action="store_true", help="replace the records that changed")
    p.add_argument("--out", default=None, help="write the comparison as JSON here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    shipped = shipped_dir()
    names = args.names or sorted(f.stem for f in shipped.glob("*.pt"))
    results, changed = {}, 0
    print(f"{'checkpoint':<14} {'record':<28} {'coverage then':>13} {'now':>8}  same")
    for name in names:
        try:
            report = reevaluate_shipped(shipped / f"{name}.pt", write=args.write)
        except CheckpointError as e:
            print(f"reevaluate_shipped: {e}", file=sys.stderr)
            return 2
        for key, r in report.items():
            changed += not r["same"]
            print(f"{name:<14} {key:<28} {_coverage(r['recorded']):>13} {_coverage(r['now']):>8}"
                  f"  {'yes' if r['same'] else 'NO'}", flush=True)
        results[name] = report
    print(f"{changed} record(s) changed" + (" and rewritten" if args.write and changed else ""))
    if args.out:
        Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
