"""The maintenance and analysis scripts in tools/."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


def _tool(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_planner_choices_counts_every_env_at_every_replan_and_leaves_the_planner_as_is():
    from torchrl.envs import TransformedEnv

    from safe_coverage import CBFShield, CoverageEnv
    from safe_coverage.envs import make_config
    from safe_coverage.evaluation import run_episodes
    from safe_coverage.policies.factory import controller_shield
    from safe_coverage.policies.lookahead import LookaheadPlanner

    tool = _tool("planner_choices")
    out = tool.planner_choices("a", episodes=3, seed=5, horizon=4, replan_every=3,
                               env_overrides={"max_steps": 7})
    assert out["rules"][0] == "greedy 0" and out["rules"][-1] == "hungarian 40"
    assert [r["step"] for r in out["replans"]] == [0, 3, 6]
    assert all(sum(r["counts"]) == r["live"] <= 3 and len(r["counts"]) == 9
               for r in out["replans"])
    assert out["replans"][0]["live"] == 3
    # the same planner run without the recorder covers the same
    cfg = make_config("a", max_steps=7)
    env = CoverageEnv(cfg, num_envs=3, seed=5)
    env = TransformedEnv(env, CBFShield.for_env(env, **controller_shield()))
    planner = LookaheadPlanner(cfg, horizon=4, replan_every=3, shield_options=controller_shield())
    m, _ = run_episodes(env, planner)
    assert torch.isclose(m["coverage_rate"].float().mean(), torch.tensor(out["coverage"]).float())


def test_planner_choices_refuses_bad_input_in_one_line(capsys, tmp_path):
    tool = _tool("planner_choices")
    taken = tmp_path / "choices.json"
    taken.write_text("{}")
    for argv, words in ((["--horizon", "soon"], "--horizon"),
                        (["--set", "poi_layout=weird"], "poi_layout"),
                        (["--out", str(taken)], "already exists")):
        assert tool.main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and words in err
    assert taken.read_text() == "{}"


def test_signal_stats_counts_the_probes_firing_steps_and_the_shields_corrections(tmp_path):
    from safe_coverage.experiments import shipped_checkpoint

    tool = _tool("signal_stats")
    ckpt = shipped_checkpoint("marlsp", "a")
    wide = tool.signal_stats(ckpt, episodes=3, seed=5, delta=5.9)  # fires on any link > 0.1 m
    none = tool.signal_stats(ckpt, episodes=3, seed=5, delta=0.0)  # only on disconnection
    assert wide["rcon_fire_rate"] == 1.0 and none["rcon_fire_rate"] == 0.0  # the shield keeps it connected
    assert wide["coverage"] == none["coverage"] and 0 < wide["steps"] <= 3 * 80
    assert 0.0 < wide["intervention_rate"] <= 1.0 and wide["mean_correction"] > 0.0
    out = tmp_path / "s.json"
    assert tool.main([str(ckpt), "--episodes", "2", "--out", str(out)]) == 0
    assert json.loads(out.read_text())["rows"][0]["checkpoint"] == str(ckpt)
    assert tool.main([str(ckpt), "--episodes", "2", "--out", str(out)]) == 2  # never overwritten
