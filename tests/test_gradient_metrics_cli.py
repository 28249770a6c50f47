from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict

from safe_coverage.cli import main
from safe_coverage.envs import CoverageEnv
from safe_coverage.evaluation import aggregate, episode_metrics, run_episodes
from safe_coverage.policies import GradientCoveragePolicy

DT = torch.float64


def test_gradient_direction_matches_eq28_by_autograd():
    """-de/dx_i and the repulsion term against torch.autograd on the paper's formulas."""
    env = CoverageEnv(num_envs=1, seed=0, n_pois=3, dtype=DT)
    cfg = env.config
    pol = GradientCoveragePolicy(cfg, k_cov=1.0, k_col=0.1)
    x = torch.tensor([[[5.0, 5.0], [5.8, 5.3], [9.0, 9.0], [12.0, 5.0]]], dtype=DT, requires_grad=True)
    poi = torch.tensor([[[6.0, 6.0], [4.0, 5.5], [9.5, 9.0]]], dtype=DT)
    cov = torch.tensor([[0.0, 1.0, 4.5]], dtype=DT)  # PoI 2 is covered: no pull
    d2 = (x.unsqueeze(2) - poi.unsqueeze(1)).square().sum(-1)
    P = cfg.peak_sensing * torch.exp(-d2 / cfg.sensing_radius**2) * (d2 <= cfg.sensing_radius**2)
    e = (cfg.coverage_target - (cov + P.sum(1))).clamp_min(0).sum()
    dd = (x.unsqueeze(2) - x.unsqueeze(1)).square().sum(-1)
    ratio = (dd - cfg.sensing_radius**2) / (dd - (2 * cfg.uav_radius) ** 2 + torch.eye(4) * 1e9)
    pot = (ratio.clamp_max(0.0) ** 2 * (1 - torch.eye(4, dtype=DT))).sum()
    # sum_i sum_j P_ij counts each pair twice; dP_ij/dx_i = 0.5 d(sum)/dx_i
    v_ref = -(torch.autograd.grad(e, x, retain_graph=True)[0]) - 0.1 * 0.5 * torch.autograd.grad(pot, x)[0]
    v = pol.velocity_command(x.detach(), poi, cov)
    assert torch.allclose(v[0, :2], v_ref[0, :2].renorm(2, 0, cfg.v_max), atol=1e-9)
    # UAVs 2 and 3 sense no uncovered PoI: they head for the nearest one (PoI 0) at v_max
    for i in (2, 3):
        heading = poi[0, 0] - x[0, i].detach()
        assert torch.allclose(v[0, i], heading / heading.norm() * cfg.v_max, atol=1e-9)


def test_gradient_policy_outputs_bounded_acceleration():
    env = CoverageEnv(num_envs=16, seed=0)
    pol = GradientCoveragePolicy(env.config)
    td = pol(env.reset())
    u = td["agents", "action"]
    assert u.shape == (16, 4, 2) and torch.isfinite(u).all()
    assert (u.norm(dim=-1) <= env.config.u_max + 1e-6).all()
    with pytest.raises(ValueError, match="k_col"):
        GradientCoveragePolicy(env.config, k_col=-1.0)
    with pytest.raises(ValueError, match="continuous"):
        GradientCoveragePolicy(CoverageEnv(action_type="discrete").config)


def test_gradient_baseline_covers_scenario_a():
    """The paper: the gradient law always completes coverage (in 62 steps on average)."""
    env = CoverageEnv(num_envs=100, seed=0, max_steps=250)
    metrics, _ = run_episodes(env, GradientCoveragePolicy(env.config))
    assert metrics["completed"].mean() >= 0.95
    assert metrics["coverage_rate"].mean() >= 0.99
    assert metrics["steps"].mean() < 150


def _fake_rollout(done_at, connected, collision, T=5, M=2):
    B = len(done_at)
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    for b, t in enumerate(done_at):
        if t is not None:
            done[b, t] = True
    cov = torch.zeros(B, T, M)
    cov[0, :, :] = 5.0
    nxt = TensorDict(
        {
            "done": done, "terminated": done.clone(),
            "poi_coverage": cov,
            "connected": torch.tensor(connected).view(B, T, 1),
            "collision": torch.tensor(collision).view(B, T, 1),
            ("agents", "reward"): torch.ones(B, T, 3, 1),
        },
        [B, T],
    )
    return TensorDict({"next": nxt}, [B, T])


def test_episode_metrics_definitions():
    td = _fake_rollout(
        done_at=[1, None],
        connected=[[True, True, False, False, False], [True, False, True, True, True]],
        collision=[[False, False, True, True, True], [False, True, False, False, False]],
    )
    m = episode_metrics(td, coverage_target=4.0)
    assert m["steps"].tolist() == [2.0, 5.0]
    assert m["completed"].tolist() == [1.0, 0.0]
    assert m["coverage_rate"].tolist() == [1.0, 0.0]
    # env 0's episode ends at t=1: later steps belong to the next episode and are ignored
    assert m["connectivity_episode"].tolist() == [1.0, 0.0]
    assert m["connectivity_step_rate"].tolist() == pytest.approx([1.0, 0.8])
    assert m["collision_episode"].tolist() == [0.0, 1.0]
    assert m["collision_step_rate"].tolist() == pytest.approx([0.0, 0.2])
    assert m["episode_reward"].tolist() == [2.0, 5.0]
    agg = aggregate(m)
    assert agg["steps"]["mean"] == 3.5
    assert agg["steps"]["ci95"] == pytest.approx(1.96 * math.sqrt(4.5) / math.sqrt(2))


def test_cli_rollout_writes_metrics_and_picture(tmp_path):
    out = tmp_path / "run"
    rc = main(["rollout", "--scenario", "c", "--policy", "gradient", "--episodes", "8",
               "--max-steps", "30", "--out", str(out), "--quiet"])
    assert rc == 0
    res = json.loads((out / "metrics.json").read_text())
    assert res["episodes"] == 8 and res["config"]["n_obstacles"] == 5
    assert len(res["per_episode"]["steps"]) == 8
    assert 0.0 <= res["metrics"]["coverage_rate"]["mean"] <= 1.0
    png = (out / "trajectory.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_rollout_draws_no_progress_bar_into_a_captured_log(tmp_path, capsys):
    """Without --quiet the table is printed, but the bar only goes to a terminal."""
    assert main(["rollout", "--episodes", "2", "--max-steps", "5", "--out", str(tmp_path)]) == 0
    out, err = capsys.readouterr()
    assert "coverage_rate" in out
    assert "\r" not in err and "rollout gradient" not in err, err


def test_cli_rejects_unknown_override(tmp_path, capsys):
    assert main(["rollout", "--episodes", "2", "--set", "sensing_radus=2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("safe-coverage: error: unknown CoverageConfig field(s) ['sensing_radus']")
    assert "valid fields" in err and "sensing_radius" in err


def test_table1_gradient_cells_and_files(tmp_path):
    from safe_coverage.experiments import PAPER_TABLE_I, Cell, evaluate_cell, write_table
    from safe_coverage.training import CheckpointError

    with pytest.raises(CheckpointError, match="missing.pt does not exist"):
        evaluate_cell("maddpg", "d", episodes=2, checkpoint=tmp_path / "missing.pt")
    cells = [evaluate_cell("gradient", "d", episodes=6, seed=1, gradient_max_steps=60),
             Cell("maddpg", "d", None, note="no checkpoint shipped")]
    assert cells[0].metrics["coverage_rate"]["n"] == 6 and cells[0].checkpoint is None
    md = write_table(cells, tmp_path / "t")
    assert "| (d) | gradient |" in md and "1, 121, 0, 0.03" in md
    rows = json.loads((tmp_path / "t" / "table1.json").read_text())["rows"]
    assert rows[0]["paper_steps"] == PAPER_TABLE_I["gradient"]["d"][1]
    assert (tmp_path / "t" / "table1.csv").read_text().startswith("algo,")


def test_cli_evaluate_out_of_distribution_with_figures(tmp_path, capsys):
    """--set changes the env (scattered PoIs); --figures writes each cell's trajectory and
    one side-by-side comparison (Fig. 9); a checkpoint of another scenario is refused."""
    out = tmp_path / "ood"
    assert main(["evaluate", "--scenarios", "a", "--algos", "marlsp,gradient", "--episodes", "3",
                 "--gradient-max-steps", "40", "--set", "poi_layout=scattered", "--figures",
                 "--out", str(out), "--quiet"]) == 0
    data = json.loads((out / "table1.json").read_text())
    assert data["meta"]["env_overrides"] == {"poi_layout": "scattered"}
    assert [r["algo"] for r in data["rows"]] == ["marlsp", "gradient"]
    assert all(r["coverage"] is not None for r in data["rows"])
    assert all(r["paper_coverage"] is None for r in data["rows"])  # not the paper's env
    assert data["rows"][0]["connectivity"] == 1.0 and data["rows"][0]["collision"] == 0.0
    for name in ("trajectory_marlsp_a.png", "trajectory_gradient_a.png", "compare_a.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    from safe_coverage.experiments import evaluate_cell, shipped_checkpoint
    from safe_coverage.training import CheckpointError

    with pytest.raises(CheckpointError, match="holds scenario 'a', not 'b'"):
        evaluate_cell("marlsp", "b", episodes=2, checkpoint=shipped_checkpoint("marlsp", "a"))


def test_training_curves_from_csv_logs(tmp_path):
    from safe_coverage.viz import plot_training_curves, read_scalar

    d = tmp_path / "run" / "csv" / "scalars" / "train"
    d.mkdir(parents=True)
    (d / "coverage_rate.csv").write_text("1024,0.2\n2048,0.4\n")
    x, y = read_scalar(tmp_path / "run", "train/coverage_rate")
    assert x.tolist() == [1024.0, 2048.0] and y.tolist() == [0.2, 0.4]
    assert read_scalar(tmp_path / "run", "train/steps")[0].size == 0
    png = plot_training_curves({"run": tmp_path / "run"}, tmp_path / "curves.png")
    assert png.read_bytes()[:4] == b"\x89PNG"


def test_shield_metrics_read_the_steps_own_outputs():
    td = _fake_rollout(done_at=[None], connected=[[True] * 5], collision=[[False] * 5])
    td.set(("next", "agents", "shield_intervened"), torch.ones(1, 5, 3, 1, dtype=torch.bool))
    td.set(("agents", "shield_intervened"), torch.zeros(1, 5, 3, 1, dtype=torch.bool))  # lags
    td.set(("next", "agents", "shield_correction"), torch.full((1, 5, 3, 1), 0.5))
    td.set(("next", "shield_fallback"), torch.zeros(1, 5, 1, dtype=torch.bool))
    m = episode_metrics(td, coverage_target=4.0)
    assert m["shield_intervention_rate"].tolist() == [1.0]
    assert m["shield_correction"].tolist() == [0.5]
    assert m["shield_fallback_rate"].tolist() == [0.0]
