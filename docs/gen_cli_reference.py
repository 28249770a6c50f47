"""Write docs/api/cli.md, the command-line reference, from the `safe-coverage` parser.

Run ``python docs/gen_cli_reference.py`` after changing an option; ``tests/test_docs.py``
fails while the page differs from what this script writes.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

PAGE = Path(__file__).resolve().parent / "api" / "cli.md"

INTRO = """\
# Command line

`pip install -e .` installs the `safe-coverage` command; `python -m safe_coverage` is the
same. Every subcommand prints its options with `--help`. A user error (an unknown flag or
value, a missing file, an invalid configuration) prints one line,
`safe-coverage: error: ...`, naming what is wrong and what is accepted, and exits with
status 2; `--debug` shows the traceback instead.

`--set KEY=VALUE ...` is one grammar in every subcommand: the value is read as YAML and
converted to the type of the field it sets (`lr_actor=1e-3`, `exploration_frames=2e6`,
`spawn_center=[5,5]`, `time_budget_s=none`); an unknown key or a value of the wrong
type fails with the field's name and what it accepts. `train` takes `TrainConfig` keys,
`env.FIELD` for the env's `CoverageConfig` and `shield.KEY` for the shield; `rollout`,
`evaluate` and `demo` take `CoverageConfig` fields (with or without `env.`).

Typical calls:

```bash
safe-coverage rollout --scenario a --policy gradient --episodes 100 --max-steps 200 --out out/gradient_a
safe-coverage rollout --scenario c --policy random --shield joint --backend daqp --out out/random_c
safe-coverage train --algo marlsp --scenario a --preset fast --seed 0 --logdir runs/marlsp_a
safe-coverage train --algo marlsp --scenario a --logdir runs/marlsp_a --resume --set total_frames=2e6
safe-coverage ship runs/marlsp_a --out my_checkpoints --episodes 100
safe-coverage evaluate --scenarios a --algos marlsp --episodes 100 --checkpoint-dir my_checkpoints --out out/table1
safe-coverage demo --checkpoint runs/marlsp_a/checkpoints/final.pt --episodes 10
```

A run folder belongs to one run: `train` refuses a folder that holds a run unless
`--resume` (continue it from `checkpoints/last.pt`) or `--overwrite` (delete it and start
again); without `--logdir` every run gets a new `runs/ALGO_SCENARIO_sSEED_TIMESTAMP`.
In the same way `rollout`, `evaluate` and `demo` refuse, before they run anything, an
`--out` folder that already holds the files they write, and `ship` a `NAME.pt` or
`NAME.json` already in its `--out`; `--overwrite` replaces them.

This reference is generated from the parser (`python docs/gen_cli_reference.py`).
"""


def _flags(action: argparse.Action) -> str:
    if not action.option_strings:
        return f"`{action.metavar or action.dest}`"
    names = ", ".join(f"`{s}`" for s in action.option_strings)
    if action.nargs == 0:
        return names
    metavar = action.metavar or (
        "{" + ",".join(map(str, action.choices)) + "}" if action.choices else action.dest.upper())
    if action.nargs == "*":
        metavar = f"[{metavar} ...]"
    return f"{names} `{metavar}`"


def _default(action: argparse.Action) -> str:
    if action.nargs == 0 or action.default in (None, "", [], argparse.SUPPRESS):
        return ""
    return f"`{action.default}`"


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|")


def _section(name: str, parser: argparse.ArgumentParser) -> list[str]:
    usage = parser.format_usage().removeprefix("usage: ").strip()
    lines = [f"## `{name}`", "", _cell(parser.description or ""), "", "```text", usage, "```", "",
             "| option | default | meaning |", "|---|---|---|"]
    for action in parser._actions:
        if isinstance(action, (argparse._HelpAction, argparse._SubParsersAction)):
            continue
        helptext = action.help or ""
        lines.append(f"| {_flags(action)} | {_default(action)} | {_cell(helptext)} |")
    return [*lines, ""]


def render() -> str:
    """The page's Markdown."""
    from safe_coverage.cli import build_parser

    os.environ["COLUMNS"] = "100"  # argparse wraps the usage lines to the terminal's width
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    out = [INTRO, *_section("safe-coverage", parser)]
    for name, p in sub.choices.items():
        out += _section(f"safe-coverage {name}", p)
    out += ["## Python entry point", "", "::: safe_coverage.cli", "    options:",
            "      show_root_heading: true", "      members: [main, build_parser, format_table]", ""]
    return "\n".join(out)


if __name__ == "__main__":
    if "--stdout" in sys.argv:  # what the page should hold (tests compare)
        sys.stdout.write(render())
    else:
        PAGE.write_text(render())
        print(f"wrote {PAGE}", file=sys.stderr)
