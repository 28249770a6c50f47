"""Mutation testing of the safety-critical modules, with a kill rate per module.

Runs mutmut (configured in ``pyproject.toml``, ``[tool.mutmut]``) on a copy of the
checkout (``--tree worktree``: tracked and untracked files as they are; ``--tree head``:
the last commit), so the checkout is never touched. ``--group`` picks one part of the
code with the test files that judge it (``GROUPS``); every mutant of that part runs
(``--sample 0``) or a uniform random sample per module, with one worker, one torch
thread, mutmut's per-mutant CPU-time limit (``timeout_multiplier``,
``timeout_constant``) and a wall-clock limit for the whole run. Modules run one at a
time, the smallest first, so a stopped run has measured whole modules (the report marks
the others partial). For each mutant mutmut
runs, fastest first, only the selected tests that reach the mutated function. Prints
and writes (``--out``) the kill rate per module: a timed-out mutant counts as killed, a
mutant that no selected test reaches as survived.

Examples:
    OMP_NUM_THREADS=1 python tools/mutation.py --group training --sample 0 --tree head \
        --out benchmarks/results/mutation_training.json
    python tools/mutation.py --group training --report-only    # re-read a run
    python tools/mutation.py --group training --retest-survivors  # after new tests
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
KILLED = {"killed", "timeout", "segfault"}
LINE = re.compile(r"^\s*(?P<name>\S+__mutmut_\d+): (?P<status>.+?)\s*$")

TRAINER_SAVE_LOAD = "state|_rollout_state|_hold_carrier|_restore_streams|save|load"
SHIELD_TESTS = ["tests/test_certificate.py", "tests/test_shield.py",
                "tests/test_shield_options.py", "tests/test_robust.py",
                "tests/test_safety_independent.py", "tests/test_builders_reference.py"]


@dataclass(frozen=True)
class Group:
    """One part of the code: the files mutmut mutates, which of their mutants count
    (a regex on mutant names) and the tests that judge them."""

    files: tuple[str, ...]
    mutants: str
    tests: tuple[str, ...]
    deselect: tuple[str, ...] = ()


GROUPS = {
    "training": Group(
        ("safe_coverage/training/checkpoint.py", "safe_coverage/training/trainer.py"),
        rf"^safe_coverage\.training\.(checkpoint\.|trainer\.xǁTrainerǁ({TRAINER_SAVE_LOAD})__)",
        ("tests/test_checkpoint.py",
         "tests/test_training.py::test_resume_mid_episode_continues_bit_for_bit",
         "tests/test_training.py::test_fresh_trainer_loads_every_part_of_a_checkpoint",
         "tests/test_training.py::test_corrupt_and_mismatched_checkpoints_fail_clearly")),
    "certificate": Group(
        ("safe_coverage/shield/certificate.py", "safe_coverage/shield/certify.py"),
        r"^safe_coverage\.shield\.(certificate|certify)\.", tuple(SHIELD_TESTS)),
    # the builders' own tests and the shield's; a survivor runs every selected test that
    # reaches its function (here most of them), so the rollout, options, robust and
    # property suites (410 s of the certificate group's 430 s) are left out
    "constraints": Group(
        ("safe_coverage/shield/constraints/*",), r"^safe_coverage\.shield\.constraints\.",
        ("tests/test_constraints_unit.py", "tests/test_constraints_base_unit.py",
         "tests/test_connectivity_unit.py", "tests/test_builders_reference.py",
         "tests/test_certificate.py", "tests/test_shield.py"),
        ("tests/test_shield.py::test_property_exactly_safe",
         "tests/test_shield.py::test_property_minimal_correction")),
    "model": Group(
        ("safe_coverage/envs/model.py", "safe_coverage/envs/graph.py"),
        r"^safe_coverage\.envs\.(model|graph)\.",
        ("tests/test_model_unit.py", "tests/test_env.py")),
    "env": Group(
        ("safe_coverage/envs/coverage_env.py",), r"^safe_coverage\.envs\.coverage_env\.",
        ("tests/test_env_unit.py", "tests/test_env.py", "tests/test_safety_independent.py")),
}
SKIP = ["-k", "not parallel and not compile and not planar_path and not native_solves"]


def copy_tree(dst: Path, tree: str = "worktree") -> None:
    """The checkout's files into ``dst``: ``"worktree"``, tracked and untracked (not
    ignored) files as they are; ``"head"``, the last commit (other edits in progress
    left out)."""
    if tree == "head":
        archive = subprocess.run(["git", "archive", "HEAD"], cwd=ROOT, check=True,
                                 capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(dst)], input=archive, check=True)
        return
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
        capture_output=True,
    ).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dst / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / rel)


def run_mutmut(work: Path, env: dict, names: list[str], limit_s: float) -> None:
    """``mutmut run`` on ``names`` in its own process group, all of it stopped at the limit
    (mutmut's workers outlive a killed parent)."""
    with open(work / "mutmut.log", "a") as log:
        proc = subprocess.Popen([sys.executable, "-m", "mutmut", "run", "--max-children", "1",
                                 *names], cwd=work, env=env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
        try:
            proc.wait(timeout=limit_s)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGTERM)
            time.sleep(5)
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
            print("wall-clock limit reached; unfinished mutants count as not checked")


def run_by_module(work: Path, env: dict, names: list[str], limit_s: float) -> None:
    """``run_mutmut`` one module at a time, the module with the fewest mutants first, so a
    run stopped at the wall-clock limit has measured whole modules (and one partly)."""
    by_mod: dict[str, list[str]] = defaultdict(list)
    for n in names:
        by_mod[module_of(n)].append(n)
    end = time.time() + limit_s
    for mod in sorted(by_mod, key=lambda m: (len(by_mod[m]), m)):
        left = end - time.time()
        if left <= 0:
            print(f"wall-clock limit reached before {mod}")
            return
        print(f"{mod}: {len(by_mod[mod])} mutants", flush=True)
        run_mutmut(work, env, by_mod[mod], left)


def _set_list(text: str, key: str, values: list[str]) -> str:
    sel = re.compile(rf"^{key} = \[.*?^\]\n", re.S | re.M)
    if not sel.search(text):
        raise SystemExit(f"pyproject.toml's [tool.mutmut] has no {key} to replace")
    return sel.sub(lambda _: f"{key} = {json.dumps(values)}\n", text, count=1)


def select_group(work: Path, group: Group) -> None:
    """Point the copy's ``[tool.mutmut]`` at one group: its files and its tests."""
    path = work / "pyproject.toml"
    text = _set_list(path.read_text(), "only_mutate", list(group.files))
    deselect = [arg for test in group.deselect for arg in ("--deselect", test)]
    path.write_text(_set_list(text, "pytest_add_cli_args_test_selection",
                              [*group.tests, *deselect, *SKIP]))


def module_of(mutant: str) -> str:
    """``safe_coverage.envs.graph.x_adjacency__mutmut_3`` -> ``safe_coverage.envs.graph``."""
    head = mutant.split("__mutmut_")[0]
    parts = head.split(".")
    return ".".join(parts[:-1])


def results(workdir: Path, env: dict) -> dict[str, str]:
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"],
                         cwd=workdir, env=env, capture_output=True, text=True).stdout
    return {m["name"]: m["status"] for m in map(LINE.match, out.splitlines()) if m}


def report(status: dict[str, str], picked: list[str] | None) -> dict:
    names = picked if picked is not None else list(status)
    per: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for name in names:
        per[module_of(name)][status.get(name, "not checked")] += 1
    table = {}
    for mod in sorted(per):
        counts = dict(per[mod])
        done = sum(v for k, v in counts.items() if k not in ("not checked", "skipped"))
        killed = sum(counts.get(k, 0) for k in KILLED)
        table[mod] = {"counts": counts, "tested": done, "killed": killed,
                      "rate": killed / done if done else None,
                      "complete": done == sum(counts.values())}
    tested = sum(r["tested"] for r in table.values())
    killed = sum(r["killed"] for r in table.values())
    return {"modules": table, "tested": tested, "killed": killed,
            "rate": killed / tested if tested else None}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--group", choices=sorted(GROUPS), default=None,
                    help="one part of the code with its own tests (default: every module, "
                         "the pyproject's test selection)")
    ap.add_argument("--tree", choices=["worktree", "head"], default="worktree",
                    help="copy the working tree as it is, or the last commit")
    ap.add_argument("--workdir", type=Path, default=None,
                    help="default: /tmp/safe-coverage-mutation/GROUP")
    ap.add_argument("--sample", type=int, default=40, help="mutants per module (0: all)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--minutes", type=float, default=40.0, help="wall-clock limit of the run")
    ap.add_argument("--only", default=None,
                    help="regex on mutant names to restrict the run (or the rerun)")
    ap.add_argument("--out", type=Path, default=None, help="write the report as JSON")
    ap.add_argument("--report-only", action="store_true", help="read the results of a run")
    ap.add_argument("--retest-survivors", action="store_true",
                    help="copy the current tests into an existing workdir and rerun its "
                         "survivors (and every mutant a changed test file reaches)")
    args = ap.parse_args(argv)

    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    work = args.workdir or Path("/tmp/safe-coverage-mutation") / (args.group or "all")
    pattern = args.only
    if args.group is not None:
        pattern = GROUPS[args.group].mutants if args.only is None else args.only
    picked = None
    pick_file = work / "picked.json"
    if not (args.report_only or args.retest_survivors):
        if work.exists():
            shutil.rmtree(work)
        work.mkdir(parents=True)
        copy_tree(work, args.tree)
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                              capture_output=True, text=True).stdout.strip()
        (work / "measured.json").write_text(json.dumps(
            {"commit": head, "tree": args.tree, "group": args.group}))
        if args.group is not None:
            select_group(work, GROUPS[args.group])
        # generate every mutant (a filter that matches none stops mutmut right after)
        subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", "1",
                        "no-such-mutant"], cwd=work, env=env, capture_output=True)
        names = sorted(results(work, env))
        if not names:
            print("mutmut generated no mutants (see its output in the workdir)")
            return 2
        by_mod: dict[str, list[str]] = defaultdict(list)
        for n in names:
            if pattern is None or re.search(pattern, n):
                by_mod[module_of(n)].append(n)
        rng = random.Random(args.seed)
        picked = []
        for mod in sorted(by_mod):
            pool = by_mod[mod]
            picked += pool if args.sample <= 0 else rng.sample(pool, min(args.sample, len(pool)))
        pick_file.write_text(json.dumps(picked))
        print(f"{len(names)} mutants, running {len(picked)} "
              f"({args.sample or 'all'} per module) for at most {args.minutes:g} min")
        t0 = time.time()
        run_by_module(work, env, picked, args.minutes * 60)
        print(f"ran {time.time() - t0:.0f} s")
    else:
        picked = json.loads(pick_file.read_text()) if pick_file.is_file() else None
        if args.retest_survivors:
            status = results(work, env)
            (work / "before_retest.json").write_text(json.dumps(status))
            # mutmut forgets the verdicts of every mutant a changed test file reaches:
            # those are "not checked" now and run again with the survivors
            again = [n for n in (picked or status)
                     if status.get(n, "not checked") in ("survived", "no tests", "not checked")
                     and (args.only is None or re.search(args.only, n))]
            for rel in ("tests", "pyproject.toml"):
                src, dst = ROOT / rel, work / rel
                if src.is_dir():
                    shutil.copytree(src, dst, dirs_exist_ok=True)
                else:
                    shutil.copy2(src, dst)
            if args.group is not None:
                select_group(work, GROUPS[args.group])
            meta = work / "measured.json"
            if meta.is_file():  # the code measured stays; the tests are the checkout's now
                head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                                      capture_output=True, text=True).stdout.strip()
                meta.write_text(json.dumps({**json.loads(meta.read_text()),
                                            "survivors_rerun_with_tests_of": head}))
            print(f"rerunning {len(again)} survivors with the current tests")
            run_by_module(work, env, again, args.minutes * 60)
    status = results(work, env)
    before = work / "before_retest.json"
    if before.is_file():
        # mutmut forgets the verdicts of the mutants a changed test file reaches; the tests
        # are only ever added to, so a mutant killed before and not rerun stays killed
        old = json.loads(before.read_text())
        status = {n: (old[n] if v == "not checked" and n in old else v)
                  for n, v in {**old, **status}.items()}
    rep = report(status, picked)
    rep["command"] = "python tools/mutation.py " + " ".join(argv if argv is not None else sys.argv[1:])
    if (work / "measured.json").is_file():
        rep["measured"] = json.loads((work / "measured.json").read_text())
        print(f"measured on {rep['measured']['commit']} ({rep['measured']['tree']})")
    for mod, r in rep["modules"].items():
        rate = "n/a" if r["rate"] is None else f"{100 * r['rate']:.0f} %"
        whole = "" if r["complete"] else " (partial)"
        print(f"{mod:45s} {r['killed']:4d}/{r['tested']:<4d} killed  {rate:>6s}{whole}  "
              f"{r['counts']}")
    if rep["rate"] is not None:
        print(f"{'all':45s} {rep['killed']:4d}/{rep['tested']:<4d} killed  {100 * rep['rate']:.1f} %")
    survivors = sorted(n for n in (picked or status) if status.get(n) in ("survived", "no tests"))
    rep["survived"] = survivors
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rep, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
