"""Training curves against wall-clock time, rebuilt from a run's CSV logs."""

from __future__ import annotations

import numpy as np

from safe_coverage.viz import plot_coverage_vs_time, wall_clock


def _write(run, name, rows):
    f = run / "csv" / "scalars" / f"{name}.csv"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_text("frames,value\n" + "".join(f"{a},{b}\n" for a, b in rows))


def test_wall_clock_sums_each_iterations_time(tmp_path):
    run = tmp_path / "run"
    _write(run, "time/fps", [(1000, 100.0), (2000, 50.0), (4000, 200.0)])
    frames, seconds = wall_clock(run)
    assert frames.tolist() == [1000, 2000, 4000]
    assert np.allclose(seconds, [10.0, 30.0, 40.0])  # 1000/100, +1000/50, +2000/200
    assert len(wall_clock(tmp_path / "missing")[0]) == 0


def test_coverage_vs_time_plot_is_written(tmp_path):
    run = tmp_path / "run"
    _write(run, "time/fps", [(1000, 100.0), (2000, 100.0)])
    _write(run, "eval/coverage_rate", [(2000, 0.9)])
    out = plot_coverage_vs_time({"run": run}, tmp_path / "fig.png", baselines={"greedy": 0.95})
    assert out.is_file() and out.stat().st_size > 1000
