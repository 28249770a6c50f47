"""Every code block of the README and the docs runs as written.

Python blocks are executed, each on its own (so a missing import fails), in a temporary
folder with one torch thread. Shell blocks are checked line by line: every
``safe-coverage ...`` call parses with the real parser, and its ``--set`` items,
algorithms and scenarios are validated as the command would validate them; every
``python FILE`` names an existing file.

A block may be preceded (just above its fence) by markers, HTML comments that the
rendered page does not show:

- ``<!-- docs-test: replace OLD => NEW; OLD2 => NEW2 -->``: run the block with these
  substitutions, for tiny sizes in long examples (every OLD must occur in the block);
- ``<!-- docs-test: setup CODE -->``: run ``CODE`` first (statements separated by
  ``"; "``; e.g. to stand in for the sensor readings of a robot), then the block;
- ``<!-- docs-test: skip REASON -->``: only compile the block (it needs what a test
  machine lacks, e.g. ROS 2); the reason is required.

Text blocks (no language, ``text``, ``yaml``, ``json``) are not code and are not run.
"""

from __future__ import annotations

import re
import shlex
import textwrap
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
FENCE = re.compile(r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
                   re.M | re.S)
MARKER = re.compile(r"<!--\s*docs-test:\s*(?P<kind>replace|setup|skip)\s*(?P<arg>.*?)\s*-->", re.S)
SHELL = {"bash", "sh", "shell", "console"}


def _blocks():
    for page in PAGES:
        text = page.read_text()
        for m in FENCE.finditer(text):
            lang = m.group("lang")
            body = textwrap.dedent(m.group("body"))
            if "--8<--" in body:  # an included example script: tests/test_examples.py runs it
                continue
            line = text.count("\n", 0, m.start()) + 1
            markers, before = [], text[:m.start()].rstrip()
            while before.endswith("-->") and "<!--" in before:
                start = before.rindex("<!--")
                found = MARKER.fullmatch(before[start:])
                if found is None:
                    break
                markers.insert(0, (found.group("kind"), " ".join(found.group("arg").split())))
                before = before[:start].rstrip()
            yield pytest.param(page, line, lang, body, markers,
                               id=f"{page.relative_to(ROOT)}:{line}")


BLOCKS = list(_blocks())
PYTHON = [b for b in BLOCKS if b.values[2] == "python"]
SHELLS = [b for b in BLOCKS if b.values[2] in SHELL]


def test_the_pages_have_code_blocks():
    assert len(PYTHON) >= 10 and len(SHELLS) >= 10
    known = {"python", "", "text", "yaml", "json", "toml", *SHELL}
    odd = [b.id for b in BLOCKS if b.values[2] not in known]
    assert not odd, f"blocks in a language this test does not check: {odd}"


@pytest.mark.parametrize("page,line,lang,body,markers", PYTHON)
def test_python_block_runs(page, line, lang, body, markers, tmp_path, monkeypatch):
    where = f"{page.relative_to(ROOT)}:{line}"
    setup = []
    for kind, arg in markers:
        if kind == "skip":
            assert arg, f"{where}: a skip marker needs a reason"
            compile(body, where, "exec")
            return
        if kind == "replace":
            for pair in arg.split(";"):
                old, sep, new = pair.partition("=>")
                old, new = old.strip(), new.strip()
                assert sep and old in body, f"{where}: replace marker: {old!r} is not in the block"
                body = body.replace(old, new)
        if kind == "setup":
            setup.append(arg)
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        namespace: dict = {"__name__": "__main__"}
        for code in setup:
            exec(compile(code.replace("; ", "\n"), f"{where} (setup)", "exec"), namespace)
        exec(compile(body, where, "exec"), namespace)
    finally:
        torch.set_num_threads(threads)


def _commands(body: str) -> list[list[str]]:
    """The shell lines of a block as argument lists (comments, continuations and
    ``&&``/``;`` chains handled)."""
    text = re.sub(r"\\\n", " ", body)
    out = []
    for line in text.splitlines():
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        words = list(lexer)
        cmd: list[str] = []
        for w in [*words, ";"]:
            if w in (";", "&&", "||", "|"):
                if cmd:
                    out.append(cmd)
                cmd = []
            else:
                cmd.append(w)
    return out


def _check_safe_coverage(argv: list[str], where: str) -> None:
    from safe_coverage.cli import build_parser
    from safe_coverage.envs import make_config
    from safe_coverage.experiments import check_names
    from safe_coverage.training import load_config, parse_override_items

    parser = build_parser()
    if "--help" in argv or "-h" in argv:
        argv = [a for a in argv if a not in ("--help", "-h")]
        if argv:
            assert argv[0] in parser._subparsers._group_actions[0].choices, where
        return
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse prints the reason
        raise AssertionError(f"{where}: `safe-coverage {' '.join(argv)}` does not parse") from exc
    if args.command == "train":  # the run's config validates (presets, --set)
        load_config(args.preset, {**parse_override_items(args.set), "algo": args.algo,
                                  "scenario": args.scenario})
    elif args.command in ("rollout", "evaluate", "demo"):  # the env config validates
        overrides = parse_override_items(args.set, scope="env")
        scenarios = (args.scenarios.split(",") if args.command == "evaluate"
                     else [args.scenario or "a"])
        if args.command == "evaluate":
            check_names(args.algos.split(","), scenarios)
        for sc in scenarios:
            make_config(sc, **overrides)


@pytest.mark.parametrize("page,line,lang,body,markers", SHELLS)
def test_shell_block_commands_are_valid(page, line, lang, body, markers):
    where = f"{page.relative_to(ROOT)}:{line}"
    for argv in _commands(body):
        while argv and re.fullmatch(r"[A-Z_]+=\S*", argv[0]):  # VAR=value prefixes
            argv = argv[1:]
        if not argv:
            continue
        if argv[0] == "safe-coverage":
            _check_safe_coverage(argv[1:], where)
        elif argv[0] == "python" and len(argv) > 1 and argv[1] not in ("-m", "-c"):
            assert (ROOT / argv[1]).is_file(), f"{where}: {argv[1]} does not exist"
        elif argv[0] == "python" and argv[1:3] == ["-m", "safe_coverage"]:
            _check_safe_coverage(argv[3:], where)


def test_cli_reference_page_is_generated_from_the_parser():
    import subprocess
    import sys

    # a fresh process: the blocks above may register extra algorithms in this one
    proc = subprocess.run([sys.executable, str(ROOT / "docs" / "gen_cli_reference.py"), "--stdout"],
                          capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    text = proc.stdout
    for name in ("rollout", "train", "evaluate", "ship", "demo"):
        assert f"## `safe-coverage {name}`" in text
    assert "`--checkpoint-dir`" in text and "`--overwrite`" in text
    assert (ROOT / "docs" / "api" / "cli.md").read_text() == text, (
        "docs/api/cli.md is out of date: run `python docs/gen_cli_reference.py`")


def test_docs_render_offline_and_speak_markdown():
    """MathJax is bundled (no CDN) and no docstring holds RST roles or ``.. math::``."""
    mk = (ROOT / "mkdocs.yml").read_text()
    assert "http" not in mk.split("extra_javascript:", 1)[1].split("\n\n", 1)[0]
    assert (ROOT / "docs" / "javascripts" / "mathjax" / "tex-svg.js").stat().st_size > 1_000_000
    role = re.compile(r":(class|func|meth|mod|attr|data|obj|exc):`|\.\. math::|(?<!`)``(?!`)")
    found = [f"{p.relative_to(ROOT)}:{i}" for p in sorted((ROOT / "safe_coverage").rglob("*.py"))
             for i, line in enumerate(p.read_text().splitlines(), 1) if role.search(line)]
    assert not found, f"RST markup left (write Markdown: `X`, $$...$$): {found[:20]}"


def test_the_docs_describe_the_library_not_how_it_was_built():
    """Pages, presets, shipped files and code name runs by preset, options, budget and commit;
    the measured history is in CHANGELOG.md and benchmarks/results/."""
    story = re.compile(r"\bsessions?\b|\bissue ?#\d+|\(issue\b|\bGoals \(issue", re.I)
    files = [*PAGES, *sorted((ROOT / "safe_coverage").rglob("*.py")),
             *sorted((ROOT / "safe_coverage" / "training" / "presets").glob("*.yaml")),
             *sorted((ROOT / "safe_coverage" / "checkpoints").glob("*.json")),
             *sorted((ROOT / "examples").glob("*.py")), *sorted((ROOT / "benchmarks").glob("*.py"))]
    found = [f"{f.relative_to(ROOT)}:{i}: {line.strip()[:80]}" for f in files
             for i, line in enumerate(f.read_text().splitlines(), 1) if story.search(line)]
    assert not found, "\n".join(found)
    names = [p.name for p in (ROOT / "docs" / "results_data").rglob("*") if p.is_dir()]
    assert not [n for n in names if "session" in n or re.fullmatch(r"s\d_.*", n)], names
