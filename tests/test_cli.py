"""The command line as a user meets it: errors, run folders, checkpoints, overrides, output.

User errors print one line ``safe-coverage: error: ...`` and exit with status 2; every
test here asserts the message and the status.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import pytest
import torch

from safe_coverage.cli import _run_folder, build_parser, main
from safe_coverage.experiments import shipped_checkpoint
from safe_coverage.training import TrainConfigError, load_config, parse_override_items

ROOT = Path(__file__).resolve().parents[1]
TRAIN_TINY = ["num_envs=4", "frames_per_batch=64", "total_frames=64", "init_random_frames=64",
              "batch_size=32", "updates_per_batch=1", "hidden=16", "buffer_size=512",
              "eval_every_frames=64", "eval_episodes=2", "checkpoint_every_frames=64",
              "collector=sync", "env.max_steps=16"]


def _error(capsys, argv: list[str]) -> str:
    """Run ``argv``; assert exit status 2 and one error line; return that line."""
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith("safe-coverage: error: "), err
    return err[0]


# --- 1. evaluate: the checkpoints it evaluates ---------------------------------------------------
def test_evaluate_missing_checkpoint_dir_is_an_error(capsys, tmp_path):
    out = tmp_path / "out"
    line = _error(capsys, ["evaluate", "--scenarios", "a", "--algos", "marlsp",
                           "--checkpoint-dir", str(tmp_path / "nonexistent"), "--out", str(out)])
    assert "nonexistent is not a folder" in line
    assert not out.exists()


def test_evaluate_dir_lacking_a_file_is_an_error_not_the_shipped_one(capsys, tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(shipped_checkpoint("marlsp", "a"), mine / "marlsp_a.pt")
    line = _error(capsys, ["evaluate", "--scenarios", "a", "--algos", "marlsp,maddpg",
                           "--checkpoint-dir", str(mine), "--out", str(tmp_path / "out")])
    assert "lacks maddpg_a.pt" in line and "holds marlsp_a.pt" in line


def _evaluated(out, *args: str) -> dict:
    """Run `safe-coverage evaluate ARGS --out OUT --quiet` (it must succeed) and return its
    `table1.json`."""
    assert main(["evaluate", *args, "--out", str(out), "--quiet"]) == 0
    return json.loads((out / "table1.json").read_text())


def test_evaluate_rows_name_the_exact_checkpoint(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    shutil.copy(shipped_checkpoint("marlsp", "a"), mine / "marlsp_a.pt")
    out = tmp_path / "out"
    data = _evaluated(out, "--scenarios", "a", "--algos", "marlsp,gradient", "--episodes", "2",
                      "--gradient-max-steps", "10", "--checkpoint-dir", str(mine))
    rows = {r["algo"]: r for r in data["rows"]}
    assert rows["marlsp"]["checkpoint"] == str(mine / "marlsp_a.pt")
    assert rows["gradient"]["checkpoint"] is None
    for row, cell in zip(data["rows"], data["cells"]):  # the wall clock is in the rows too
        assert row["wall_s_per_episode"] == cell["metrics"]["wall_s_per_episode"]["mean"] > 0
    assert "wall_s_per_episode" in (out / "table1.csv").read_text().splitlines()[0]
    assert [c["checkpoint"] for c in data["cells"]] == [str(mine / "marlsp_a.pt"), None]
    assert data["meta"]["checkpoint_dir"] == str(mine)
    assert str(mine / "marlsp_a.pt") in (out / "table1.md").read_text()
    # without a folder: the shipped file, named as such
    data = _evaluated(out, "--scenarios", "a", "--algos", "marlsp", "--episodes", "2", "--overwrite")
    row = data["rows"][0]
    # named inside the package: no path of this machine or install in the shipped record
    assert row["checkpoint"] == "safe_coverage/checkpoints/marlsp_a.pt"
    assert data["cells"][0]["checkpoint"] == row["checkpoint"]
    assert row["note"] == "shipped marlsp_a.pt"
    assert str(shipped_checkpoint("marlsp", "a").parent) not in (out / "table1.json").read_text()


def test_evaluate_passes_controller_options_and_records_them(tmp_path):
    """--controller-options NAME.KEY=VALUE reach NAME and NAME+shield, are written in the
    meta and the row's note; the planner that picks one rule per episode is the best of
    its rules' whole episodes, so it covers at least as much as the rule it would hold."""
    data = _evaluated(tmp_path / "out", "--scenarios", "a", "--algos", "lookahead+shield,hungarian+shield",
                      "--controller-options", "lookahead.horizon=episode", "lookahead.replan_every=80",
                      "hungarian.cohesion=40", "--episodes", "3", "--seed", "5")
    assert data["meta"]["controller_options"] == {
        "lookahead": {"horizon": "episode", "replan_every": 80}, "hungarian": {"cohesion": 40}}
    rows = {r["algo"]: r for r in data["rows"]}
    assert rows["lookahead+shield"]["note"] == "horizon=episode, replan_every=80"
    assert rows["hungarian+shield"]["note"] == "cohesion=40"
    # Hungarian with cohesion 40 is one of the planner's nine rules
    assert rows["lookahead+shield"]["coverage"] >= rows["hungarian+shield"]["coverage"]
    assert rows["lookahead+shield"]["connectivity"] == 1.0 and rows["lookahead+shield"]["collision"] == 0.0


def test_evaluate_plans_over_each_scenarios_learned_rule(tmp_path):
    """`lookahead.candidates` naming `cem` plans over that scenario's shipped rule: with it
    as the only candidate the planner runs the rule itself, step for step."""
    data = _evaluated(tmp_path / "out", "--scenarios", "a,d", "--algos", "lookahead+shield,cem",
                      "--controller-options", "lookahead.candidates=[cem]", "lookahead.replan_every=40",
                      "lookahead.horizon=2", "--episodes", "2", "--seed", "5")
    assert data["meta"]["controller_options"]["lookahead"]["candidates"] == ["cem"]
    rows = {(r["algo"], r["scenario"]): r for r in data["rows"]}
    for sc in "ad":
        plan, rule = rows["lookahead+shield", sc], rows["cem", sc]
        assert (plan["coverage"], plan["steps"]) == (rule["coverage"], rule["steps"])
        assert plan["note"].startswith("candidates=['cem']")


def test_rollout_connectivity_edges_reach_the_shield_and_the_planners_simulation(tmp_path, monkeypatch):
    from safe_coverage.shield import CBFShield

    seen = []
    real = CBFShield.for_env.__func__

    @functools.wraps(real)  # keeps the signature that the option checks read
    def spy(cls, env, **kwargs):
        seen.append(kwargs.get("connectivity_edges"))
        return real(cls, env, **kwargs)

    monkeypatch.setattr(CBFShield, "for_env", classmethod(spy))
    out = tmp_path / "r"
    assert main(["rollout", "--policy", "lookahead", "--shield", "joint", "--connectivity-edges", "mst",
                 "--controller-options", "lookahead.horizon=2", "lookahead.replan_every=4",
                 "--episodes", "2", "--max-steps", "5", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["shield_options"] == {
        "mode": "joint", "backend": "torch", "connectivity_edges": "mst"}
    assert len(seen) >= 3 and set(seen) == {"mst"}  # the env's, the planner's check, its simulation


def test_rollout_passes_controller_options(tmp_path, capsys):
    out = tmp_path / "r"
    assert main(["rollout", "--policy", "hungarian", "--controller-options", "hungarian.cohesion=40",
                 "--episodes", "2", "--max-steps", "5", "--out", str(out), "--quiet"]) == 0
    assert json.loads((out / "metrics.json").read_text())["controller_options"] == {
        "hungarian": {"cohesion": 40}}
    line = _error(capsys, ["rollout", "--policy", "greedy", "--controller-options", "hungarian.cohesion=4",
                           "--out", str(tmp_path / "x")])
    assert "hungarian is not a controller this command runs (greedy)" in line


@pytest.mark.parametrize("items,match", [
    (["lookahead.horizon=forever"], "for lookahead on (a): horizon='forever': must be a positive integer or 'episode'"),
    (["lookahead.candidates=[cemx]"], "for lookahead on (a): candidates: 'cemx' is not a candidate"),
    (["lookahead.candidates=cem"], "candidates: a list such as [cem, {hungarian: {cohesion: 0}}], got 'cem'"),
    (["lookahead.first_plan=200"], "first_plan=200: must be an integer in [0, max_steps = 80)"),
    (["lookahead.shield_options={bogus: 1}"], "shield_options: unknown key(s) ['bogus']; accepted: ['backend',"),
    (["lookahead.shield_options={eta: -1}"], "shield_options={'eta': -1}: CollisionBuilder.eta=-1"),
    (["lookahead.candidates=[default, marlsp]"], "marlsp_a.pt holds a TensorDictSequential, not an assignment rule"),
    (["lookahed.horizon=3"], "expected NAME.KEY=VALUE with NAME one of"),
    (["horizon=3"], "expected NAME.KEY=VALUE"),
    (["lookahead.foo=3"], "unknown option(s) ['foo']"),
    (["greedy.cohesion=3"], "greedy is not a controller this command runs (lookahead+shield)"),
    (["lookahead.horizon"], "KEY=VALUE"),
])
def test_evaluate_refuses_bad_controller_options_in_one_line(capsys, tmp_path, items, match):
    line = _error(capsys, ["evaluate", "--algos", "lookahead+shield", "--controller-options", *items,
                           "--out", str(tmp_path)])
    assert match in line


@pytest.mark.parametrize("flag,value,accepted", [("--algos", "marlsb", "marlsp"),
                                                 ("--scenarios", "z", "lab")])
def test_evaluate_unknown_names_list_the_accepted_ones(capsys, tmp_path, flag, value, accepted):
    line = _error(capsys, ["evaluate", flag, value, "--out", str(tmp_path)])
    assert repr(value) in line and "accepted:" in line and accepted in line


# --- 2. train: run folders ------------------------------------------------------------------------
def _train_args(**kw):
    import argparse

    ns = dict(algo="maddpg", scenario="d", seed=3, logdir=None, resume=False, overwrite=False)
    ns.update(kw)
    return argparse.Namespace(**ns)


def test_default_run_folder_is_new_and_named_by_the_run(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first = _run_folder(_train_args())
    assert re.fullmatch(r"maddpg_d_s3_\d{8}-\d{6}", first.name) and first.parent == Path("runs")
    first.mkdir(parents=True)
    second = _run_folder(_train_args())
    assert second != first and not second.exists()


def test_a_used_run_folder_is_refused(capsys, tmp_path):
    run = tmp_path / "r1"
    (run / "checkpoints").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "checkpoints" / "last.pt").write_bytes(b"first run")
    line = _error(capsys, ["train", "--algo", "iql", "--logdir", str(run), "--set", *TRAIN_TINY])
    assert "already used" in line and "--resume" in line and "--overwrite" in line
    assert (run / "checkpoints" / "last.pt").read_bytes() == b"first run"
    # --overwrite deletes only what is a run folder
    other = tmp_path / "notes"
    other.mkdir()
    (other / "thesis.tex").write_text("keep me")
    line = _error(capsys, ["train", "--logdir", str(other), "--overwrite"])
    assert "not a run folder" in line and (other / "thesis.tex").is_file()
    _error(capsys, ["train", "--logdir", str(run), "--overwrite", "--resume"])


def test_resume_on_a_missing_folder_creates_nothing(capsys, tmp_path):
    line = _error(capsys, ["train", "--resume", "--logdir", str(tmp_path / "nothere")])
    assert "nothere does not exist" in line
    assert not (tmp_path / "nothere").exists()
    line = _error(capsys, ["train", "--resume"])
    assert "--resume needs --logdir" in line


def test_overwrite_replaces_the_old_run(tmp_path):
    run = tmp_path / "r"
    (run / "csv").mkdir(parents=True)
    (run / "config.json").write_text("{}")
    (run / "csv" / "stale.csv").write_text("old")
    assert main(["train", "--algo", "maddpg", "--scenario", "d", "--logdir", str(run),
                 "--overwrite", "--quiet", "--set", *TRAIN_TINY]) == 0
    assert not (run / "csv" / "stale.csv").exists()
    assert (run / "checkpoints" / "final.pt").is_file()
    # CSV logs start with a header
    lines = (run / "csv" / "scalars" / "eval" / "coverage_rate.csv").read_text().splitlines()
    assert lines[0] == "frames,value" and lines[1].startswith("64,")


# --- 3. one typed override grammar ----------------------------------------------------------------
def test_overrides_are_coerced_to_the_field_types():
    over = parse_override_items(["lr_actor=1e-3", "exploration_frames=2e6", "gamma=0.97",
                                 "time_budget_s=none", "env.spawn_center=[5,5]",
                                 "env.obstacle_positions=[[3,4]]", "env.n_obstacles=1",
                                 "shield.eta=0.8", "progress_bar=false"])
    assert over["lr_actor"] == 1e-3 and isinstance(over["lr_actor"], float)
    assert over["exploration_frames"] == 2_000_000 and isinstance(over["exploration_frames"], int)
    assert over["time_budget_s"] is None and over["progress_bar"] is False
    assert over["env_overrides"]["spawn_center"] == (5.0, 5.0)
    assert over["env_overrides"]["obstacle_positions"] == ((3.0, 4.0),)
    cfg = load_config("fast", over)
    assert cfg.lr_actor == 1e-3 and cfg.exploration_frames == 2_000_000
    # a YAML preset reads 1e-3 as a string: coerced by the field's type too
    assert load_config("fast", {"lr_critic": "1e-3"}).lr_critic == 1e-3
    assert parse_override_items(["n_pois=10", "env.dt=0.25"], scope="env") == {"n_pois": 10,
                                                                             "dt": 0.25}


def test_none_words_are_none_before_a_unions_string_member():
    """`str | None` fields: "none" / "null" / "~" are None, not the string (the union's
    members are tried None first, not in declared order)."""
    over = parse_override_items(["ray_address=none", "init_policy_from=null", "time_budget_s=~"])
    assert over == {"ray_address": None, "init_policy_from": None, "time_budget_s": None}
    assert parse_override_items(["init_policy_from=runs/x.pt"]) == {"init_policy_from": "runs/x.pt"}


@pytest.mark.parametrize("item,match", [
    ("gamma=high", r"TrainConfig.gamma='high': expected a number"),
    ("exploration_frames=2.5", r"exploration_frames=2.5: expected an integer"),
    ("algo=ppo", r"TrainConfig.algo='ppo'"),
    ("env.spawn_center=[5]", r"spawn_center=\[5\]: expected a list of 2 values"),
    ("env.poi_layout=grid", r"poi_layout='grid': expected one of 'uniform'"),
    ("gamma", r"must look like KEY=VALUE"),
    ("batchsize=3", r"unknown TrainConfig field\(s\) \['batchsize'\].*batch_size"),
    ("shield.edge_rule=mst", r"unknown shield option 'edge_rule'.*connectivity_edges"),
])
def test_bad_overrides_name_the_field_and_the_type(item, match):
    with pytest.raises(TrainConfigError, match=match):
        over = parse_override_items([item])
        load_config("fast", over)


@pytest.mark.parametrize("command", [["rollout"], ["train"], ["evaluate"], ["demo"]])
def test_every_subcommand_reads_set_the_same_way(capsys, tmp_path, command):
    line = _error(capsys, [*command, "--set", "env.spawn_center=[5]", "--out", str(tmp_path)]
                  if command != ["train"] else [*command, "--set", "env.spawn_center=[5]"])
    assert "CoverageConfig.spawn_center=[5]: expected a list of 2 values" in line
    line = _error(capsys, [*command, "--set", "n_pois"] if command != ["train"] else
                  [*command, "--set", "gamma"])
    assert "must look like KEY=VALUE" in line


def test_rollout_sets_a_tuple_field(tmp_path, capsys, monkeypatch):
    out = tmp_path / "r"
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)  # the bar is drawn on a terminal
    assert main(["rollout", "--episodes", "2", "--max-steps", "20", "--set", "spawn_center=[5,5]",
                 "dt=0.25", "u_max=4", "--out", str(out)]) == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["config"]["spawn_center"] == [5.0, 5.0] and res["config"]["dt"] == 0.25
    err = capsys.readouterr().err
    assert "20/20" in err  # the progress bar reaches the horizon


def test_rollout_runs_its_episodes_through_run_episodes(tmp_path, capsys, monkeypatch):
    """`rollout` evaluates with `run_episodes` (the one rollout routine); --quiet draws no
    bar even on a terminal."""
    import safe_coverage.evaluation as evaluation

    calls = []
    real = evaluation.run_episodes

    def spy(env, policy, **kw):
        calls.append(kw)
        return real(env, policy, **kw)

    monkeypatch.setattr(evaluation, "run_episodes", spy)
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    assert main(["rollout", "--episodes", "2", "--max-steps", "5", "--quiet",
                 "--out", str(tmp_path / "r")]) == 0
    assert calls == [{"max_steps": 5, "coverage_target": calls[0]["coverage_target"],
                      "deterministic": True, "progress": None}]
    assert "5/5" not in capsys.readouterr().err


# --- 5. errors ---------------------------------------------------------------------------------
def test_argparse_errors_are_one_line_with_status_2(capsys):
    line = _error(capsys, ["rollout", "--scenario", "q"])
    assert "invalid choice: 'q'" in line and "'lab'" in line and "safe-coverage rollout --help" in line
    _error(capsys, ["trian"])
    _error(capsys, ["rollout", "--episodes", "many"])


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(TrainConfigError, match="gamma"):
        main(["train", "--debug", "--set", "gamma=high"])


def test_unknown_backend_is_a_user_error(capsys, tmp_path):
    line = _error(capsys, ["rollout", "--shield", "joint", "--backend", "gurobi", "--out",
                           str(tmp_path)])
    assert "unknown QP backend 'gurobi'" in line and "torch" in line


def test_rollout_refuses_shield_settings_without_a_shield(capsys, tmp_path):
    """--backend / --connectivity-edges without --shield would be ignored (and the run
    recorded as unshielded): refused in one line naming them."""
    for extra, named in ((["--backend", "daqp"], "--backend"),
                         (["--connectivity-edges", "mst"], "--connectivity-edges"),
                         (["--backend", "daqp", "--connectivity-edges", "all"],
                          "--backend and --connectivity-edges")):
        line = _error(capsys, ["rollout", *extra, "--episodes", "2", "--out", str(tmp_path)])
        assert named in line and "--shield joint" in line
    assert not (tmp_path / "metrics.json").exists()


# --- 6. demo says what it runs --------------------------------------------------------------------
def test_demo_names_the_checkpoints_algorithm_and_scenario(capsys, tmp_path):
    short = ["--set", "max_steps=8"]  # a short GIF
    assert main(["demo", "--checkpoint", str(shipped_checkpoint("iql", "a")), "--episodes", "2",
                 *short, "--out", str(tmp_path / "iql")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("IQL (iql_a.pt) on scenario (a)")
    assert main(["demo", "--checkpoint", str(shipped_checkpoint("marlsp", "b")), "--episodes", "1",
                 *short, "--out", str(tmp_path / "b")]) == 0
    out = capsys.readouterr().out
    assert out.startswith("MARLSP (marlsp_b.pt) on scenario (b), 1 episodes")
    assert "± 0.00" not in out and "(n=1)" in out  # one episode: no spread to show
    res = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert res["scenario"] == "b" and res["metrics"]["coverage_rate"]["ci95"] is None
    assert res["env_overrides"] == {"max_steps": 8}
    line = _error(capsys, ["demo", "--checkpoint", str(shipped_checkpoint("marlsp", "b")),
                           "--scenario", "a", "--out", str(tmp_path / "x")])
    assert "trained on scenario (b), not (a)" in line


# --- 7. provenance --------------------------------------------------------------------------------
def _git(cwd, *args):
    subprocess.run(["git", *args], cwd=cwd, check=True, capture_output=True,
                   env={"GIT_AUTHOR_NAME": "u", "GIT_AUTHOR_EMAIL": "u@x", "GIT_COMMITTER_NAME": "u",
                        "GIT_COMMITTER_EMAIL": "u@x", "PATH": "/usr/bin:/bin"})


def test_git_commit_is_only_the_projects_own(tmp_path):
    from safe_coverage.training.checkpoint import git_commit, project_commit

    user = tmp_path / "user_repo"  # a user's repository with the package installed inside it
    pkg = user / "venv" / "site-packages" / "safe_coverage"
    pkg.mkdir(parents=True)
    _git(user, "init", "-q")
    (user / "README").write_text("mine")
    _git(user, "add", "README")
    _git(user, "commit", "-q", "-m", "user's work")
    assert project_commit(pkg) is None
    # a checkout of the project: pyproject.toml of safe-coverage at the work tree's top
    proj = tmp_path / "checkout"
    (proj / "safe_coverage").mkdir(parents=True)
    (proj / "pyproject.toml").write_text('[project]\nname = "safe-coverage"\n')
    _git(proj, "init", "-q")
    _git(proj, "add", "pyproject.toml")
    _git(proj, "commit", "-q", "-m", "c")
    assert re.fullmatch(r"[0-9a-f]{40}", project_commit(proj / "safe_coverage"))
    # the same checkout nested in another repository's work tree is not its top: unknown
    assert git_commit()  # this checkout (or "unknown (safe-coverage X)" when installed)


def test_shipped_files_hold_no_machine_paths():
    for f in sorted((ROOT / "safe_coverage" / "checkpoints").glob("*.json")):
        text = f.read_text()
        assert not re.search(r'"/|\s/(work|home|tmp|root|Users)/', text), f.name
        assert "session" not in text.lower(), f.name
        data = torch.load(f.with_suffix(".pt"), map_location="cpu", weights_only=True)
        blob = json.dumps({"config": data["config"], "provenance": data["provenance"]}, default=str)
        assert not re.search(r'"/|\s/(work|home|tmp|root|Users)/', blob), f.with_suffix(".pt").name


def test_shipped_results_data_hold_no_machine_paths():
    """The logs and tables under docs/results_data and benchmarks/results name runs and
    checkpoints relative to the repository, never by a path of the machine that made them."""
    files = [*(ROOT / "docs" / "results_data").rglob("*.json"),
             *(ROOT / "benchmarks" / "results").rglob("*.json")]
    assert len(files) > 50
    for f in files:
        assert not re.search(r"/(work|home|root|Users)/", f.read_text()), f.relative_to(ROOT)


def test_ship_writes_into_the_run_folder_without_machine_paths(tmp_path, capsys):
    run = tmp_path / "my_run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(shipped_checkpoint("maddpg", "d"), run / "checkpoints" / "final.pt")
    (run / "summary.json").write_text(json.dumps(
        {"command": f"safe-coverage train --algo maddpg --scenario d --logdir {run}",
         "wall_time_s": 1.0}))
    assert main(["ship", str(run), "--episodes", "2", "--quiet"]) == 0
    assert capsys.readouterr().out == ""
    prov = json.loads((run / "shipped" / "maddpg_d.json").read_text())
    assert prov["source"] == "my_run/checkpoints/final.pt"
    assert prov["command"] == "safe-coverage train --algo maddpg --scenario d --logdir my_run"
    assert str(tmp_path) not in json.dumps(prov)
    from safe_coverage.training import load_checkpoint

    assert str(tmp_path) not in json.dumps(load_checkpoint(run / "shipped" / "maddpg_d.pt")["config"])


def test_reevaluate_shipped_replaces_only_a_stale_record(tmp_path):
    from safe_coverage.experiments import reevaluate_shipped, ship_run
    from safe_coverage.training.checkpoint import CheckpointError

    run = tmp_path / "my_run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(shipped_checkpoint("maddpg", "d"), run / "checkpoints" / "final.pt")
    ship_run(run, tmp_path / "out", episodes=2, seed=5)
    pt, meta = tmp_path / "out" / "maddpg_d.pt", tmp_path / "out" / "maddpg_d.json"
    fresh = json.loads(meta.read_text())
    report = reevaluate_shipped(pt)
    assert list(report) == ["eval_2_episodes_seed5"] and report["eval_2_episodes_seed5"]["same"]
    stale = {**fresh, "eval_2_episodes_seed5": {"coverage": {"mean": -1.0}}}
    meta.write_text(json.dumps(stale))
    report = reevaluate_shipped(pt)  # a check: nothing written
    assert not report["eval_2_episodes_seed5"]["same"]
    assert json.loads(meta.read_text()) == stale
    reevaluate_shipped(pt, write=True)
    assert json.loads(meta.read_text()) == fresh  # the record again, every other field kept
    meta.write_text(json.dumps({"checkpoint": "maddpg_d.pt"}))
    with pytest.raises(CheckpointError, match="no eval_EPISODES_episodes_seedSEED record"):
        reevaluate_shipped(pt)
    with pytest.raises(CheckpointError, match=r"needs its \.pt and \.json"):
        reevaluate_shipped(tmp_path / "none.pt")


# --- 8. packaging -------------------------------------------------------------------------------
def test_version_and_python_m(capsys):
    from safe_coverage import __version__

    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"safe-coverage {__version__}"
    proc = subprocess.run([sys.executable, "-m", "safe_coverage", "--version"], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == f"safe-coverage {__version__}"


def test_license_and_spdx_string():
    import tomllib

    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert meta["project"]["license"] == "MIT"
    assert any(r.startswith("setuptools>=77") for r in meta["build-system"]["requires"])
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")


def test_help_shows_defaults_and_no_markup(capsys):
    parser = build_parser()
    subs = parser._subparsers._group_actions[0].choices
    assert set(subs) == {"rollout", "train", "evaluate", "ship", "demo"}
    for name, sub in [("", parser), *subs.items()]:
        text = sub.format_help()
        assert "``" not in text and ":class:" not in text and ":func:" not in text, name
    assert "(default: 100)" in subs["rollout"].format_help()
    assert "(default: final.pt)" in subs["ship"].format_help()


# --- 10. small things -----------------------------------------------------------------------------
def test_quiet_is_quiet(capsys, tmp_path):
    assert main(["rollout", "--episodes", "2", "--max-steps", "5", "--out", str(tmp_path / "r"),
                 "--quiet"]) == 0
    assert main(["evaluate", "--scenarios", "d", "--algos", "gradient", "--episodes", "2",
                 "--gradient-max-steps", "5", "--out", str(tmp_path / "e"), "--quiet"]) == 0
    assert main(["demo", "--episodes", "1", "--set", "max_steps=5", "--out", str(tmp_path / "d"),
                 "--quiet"]) == 0
    cap = capsys.readouterr()
    assert cap.out == "" and cap.err == ""


def test_torchrl_info_lines_stay_out_of_the_progress_bar(tmp_path):
    """As a user runs it: TorchRL's INFO line ("Initialized LazyTensorStorage ...") used to
    land inside the training bar."""
    proc = subprocess.run(
        [sys.executable, "-m", "safe_coverage", "train", "--algo", "maddpg", "--scenario", "d",
         "--logdir", str(tmp_path / "run"), "--set", *TRAIN_TINY],
        capture_output=True, text=True, timeout=600, cwd=tmp_path,
        env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr[-2000:]
    both = proc.stdout + proc.stderr
    assert "[torchrl][INFO]" not in both and "LazyTensorStorage" not in both
    assert "64/64" in proc.stderr  # the bar reaches total_frames


def test_one_episode_shows_no_spread(capsys, tmp_path):
    assert main(["rollout", "--episodes", "1", "--max-steps", "5", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "± 0.000" not in out and "(n=1)" in out


def test_config_warnings_point_at_the_caller():
    from safe_coverage.envs import make_config

    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        make_config("a", v_max=1.3, u_max=3.0)  # breaks Lemma 2's bound: a warning
    assert w and Path(w[0].filename) == Path(__file__), w[0].filename


@pytest.mark.parametrize("bad", [((float("nan"), 1.0),), ((25.0, 1.0),), ((1.0, -0.5),)])
def test_obstacle_positions_must_be_finite_and_inside(bad):
    from safe_coverage.envs import ConfigError, make_config

    with pytest.raises(ConfigError, match="obstacle_positions.*inside the area"):
        make_config("c", n_obstacles=1, obstacle_positions=bad)


def test_no_import_runs_back_down_the_floors():
    """evaluation (metrics) < training < experiments (Table I, shipped policies): importing
    training loads no experiments module, and evaluation never imports training."""
    code = ("import sys, safe_coverage.training, safe_coverage.evaluation; "
            "bad = [m for m in sys.modules if m.startswith('safe_coverage.experiments')]; "
            "assert not bad, bad")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for f in (ROOT / "safe_coverage" / "evaluation").glob("*.py"):
        text = f.read_text()
        assert not re.search(r"from \.\.(training|experiments)|import safe_coverage\.(training|experiments)",
                             text), f.name


@pytest.mark.parametrize("command, written", [
    (["rollout", "--episodes", "1", "--max-steps", "3"], "metrics.json"),
    (["evaluate", "--scenarios", "a", "--algos", "greedy", "--episodes", "1", "--set",
      "max_steps=3"], "table1.json"),
    (["demo", "--episodes", "1", "--set", "max_steps=3"], "metrics.json"),
])
def test_outputs_of_an_earlier_command_are_not_replaced_without_overwrite(
        capsys, tmp_path, command, written):
    out = tmp_path / "out"
    assert main([*command, "--out", str(out), "--quiet"]) == 0
    first = (out / written).read_text()
    (out / written).write_text(first + " ")  # marks the earlier result
    line = _error(capsys, [*command, "--out", str(out), "--quiet"])
    assert str(out) in line and "already exists" in line and "--overwrite" in line
    assert (out / written).read_text() == first + " "  # refused before writing anything
    assert main([*command, "--out", str(out), "--overwrite", "--quiet"]) == 0
    assert (out / written).read_text() != first + " "


def test_ship_refuses_to_replace_a_shipped_policy_without_overwrite(capsys, tmp_path):
    from safe_coverage.experiments import ship_run

    run = tmp_path / "run"
    assert main(["train", "--algo", "iql", "--scenario", "a", "--logdir", str(run), "--quiet",
                 "--set", *TRAIN_TINY]) == 0
    ship = tmp_path / "ship"
    assert main(["ship", str(run), "--out", str(ship), "--episodes", "1", "--quiet"]) == 0
    before = (ship / "iql_a.pt").read_bytes()
    line = _error(capsys, ["ship", str(run), "--out", str(ship), "--episodes", "1"])
    assert str(ship / "iql_a.pt") in line and "--overwrite" in line
    with pytest.raises(FileExistsError, match="iql_a.pt"):
        ship_run(run, ship, episodes=1)
    assert (ship / "iql_a.pt").read_bytes() == before
    assert main(["ship", str(run), "--out", str(ship), "--episodes", "1", "--seed", "3",
                 "--overwrite", "--quiet"]) == 0
    assert "eval_1_episodes_seed3" in json.loads((ship / "iql_a.json").read_text())


def _a_run_folder(tmp_path) -> Path:
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(shipped_checkpoint("marlsp", "a"), run / "checkpoints" / "final.pt")
    return run


@pytest.mark.parametrize("argv, words", [
    (["rollout", "--episodes", "0"], "--episodes: 0 is not >= 1"),
    (["rollout", "--max-steps", "-3"], "--max-steps: -3 is not >= 1"),
    (["evaluate", "--episodes", "0"], "--episodes: 0 is not >= 1"),
    (["ship", "some_run", "--episodes", "0"], "--episodes: 0 is not >= 1"),
    (["demo", "--episodes", "-2"], "--episodes: -2 is not >= 1"),
    (["rollout", "--device", "gpu9"], "--device 'gpu9': not a torch device"),
])
def test_counts_and_devices_are_refused_in_one_line(capsys, tmp_path, argv, words):
    line = _error(capsys, [*argv, "--out", str(tmp_path / "out")] if argv[0] != "ship" else argv)
    assert words in line
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="CUDA is available here")
def test_an_unavailable_cuda_device_is_one_line(capsys, tmp_path):
    for argv in (["rollout", "--device", "cuda", "--out", str(tmp_path / "r")],
                 ["evaluate", "--algos", "gradient", "--device", "cuda:0", "--out", str(tmp_path / "e")],
                 ["train", "--device", "cuda", "--logdir", str(tmp_path / "t")]):
        assert "CUDA is not available" in _error(capsys, argv)


def test_demo_names_what_is_wrong_with_its_checkpoint(capsys, tmp_path):
    run = _a_run_folder(tmp_path)
    line = _error(capsys, ["demo", "--checkpoint", str(run), "--out", str(tmp_path / "d")])
    assert "is a folder" in line and str(run / "checkpoints" / "final.pt") in line
    text = tmp_path / "notes.txt"
    text.write_text("not a checkpoint\n")
    line = _error(capsys, ["demo", "--checkpoint", str(text), "--out", str(tmp_path / "d")])
    assert "corrupt or unreadable" in line and len(line) < 250
    line = _error(capsys, ["demo", "--set", "n_pois=10", "--episodes", "1",
                           "--out", str(tmp_path / "d")])
    assert "MLP actor" in line and "M=10" in line
    assert not (tmp_path / "d").exists()


def test_evaluate_on_a_runs_checkpoints_folder_points_at_ship(capsys, tmp_path):
    run = _a_run_folder(tmp_path)
    line = _error(capsys, ["evaluate", "--scenarios", "a", "--algos", "marlsp", "--checkpoint-dir",
                           str(run / "checkpoints"), "--out", str(tmp_path / "e")])
    assert "lacks marlsp_a.pt" in line and "safe-coverage ship" in line


def test_each_commands_set_example_is_one_it_accepts():
    """The --set example in `train --help` names TrainConfig keys and env.FIELD, which train
    accepts; the env commands' example names CoverageConfig fields."""
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    examples = {}
    for name in ("train", "rollout", "evaluate", "demo"):
        text = next(a.help for a in sub.choices[name]._actions if "--set" in a.option_strings)
        examples[name] = re.search(r"\(e\.g\. (.*)\)$", text).group(1).split(", ")
    load_config("fast", parse_override_items(examples["train"]))
    from safe_coverage.envs import make_config

    for name in ("rollout", "evaluate", "demo"):
        make_config("a", **parse_override_items(examples[name], scope="env"))


def test_evaluate_over_several_seeds_pools_the_episodes(tmp_path, capsys):
    """--seeds: every cell runs --episodes on each seed; the table shows the pooled mean
    and CI, the data files each seed's values, equal to single-seed runs."""
    args = ("--scenarios", "a", "--algos", "greedy+shield", "--episodes", "3")
    data = _evaluated(tmp_path / "pooled", *args, "--seeds", "11,12")
    one = [_evaluated(tmp_path / f"s{s}", *args, "--seed", str(s)) for s in (11, 12)]
    row, cell = data["rows"][0], data["cells"][0]
    assert data["meta"]["seeds"] == [11, 12]
    cov = [o["rows"][0]["coverage"] for o in one]
    assert row["coverage_seed11"] == pytest.approx(cov[0])
    assert row["coverage_seed12"] == pytest.approx(cov[1])
    assert row["coverage"] == pytest.approx(sum(cov) / 2)  # equal episodes per seed
    assert cell["metrics"]["coverage_rate"]["n"] == 6
    assert set(cell["per_seed"]) == {"11", "12"}
    assert cell["per_seed"]["12"]["coverage_rate"] == one[1]["cells"][0]["metrics"]["coverage_rate"]
    assert "coverage_seed11" in (tmp_path / "pooled" / "table1.csv").read_text().splitlines()[0]
    for bad, what in ((["--seeds", "1,x"], "comma-separated integers"),
                      (["--seeds", "1,1"], "distinct"),
                      (["--seed", "3", "--seeds", "1,2"], "--seed or --seeds")):
        line = _error(capsys, ["evaluate", *args, *bad, "--out", str(tmp_path / "bad")])
        assert what in line


def test_a_warning_on_the_command_line_is_one_line_and_quiet_silences_it(capsys, tmp_path):
    argv = ["rollout", "--policy", "greedy", "--episodes", "1", "--max-steps", "2",
            "--set", "v_max=1.3", "u_max=3.0"]  # breaks Lemma 2's bound: a config warning
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("safe-coverage: warning: "), err
    assert main([*argv, "--out", str(tmp_path / "b"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_rollout_runs_a_swarm_team_and_names_the_edges_a_large_team_needs(capsys, tmp_path):
    argv = ["rollout", "--scenario", "swarm16", "--policy", "greedy", "--shield", "decentralized",
            "--episodes", "2", "--max-steps", "3", "--quiet", "--out", str(tmp_path / "s16")]
    assert main(argv) == 0
    res = json.loads((tmp_path / "s16" / "metrics.json").read_text())
    assert res["scenario"] == "swarm16" and res["metrics"]["connectivity_episode"]["mean"] == 1.0
    assert res["metrics"]["collision_episode"]["mean"] == 0.0
    line = _error(capsys, ["rollout", "--scenario", "swarm256", "--policy", "zero", "--shield",
                           "decentralized", "--episodes", "1", "--max-steps", "1",
                           "--out", str(tmp_path / "s256")])
    assert "connectivity_edges='mst'" in line and "n_agents=256" in line
