"""Draw docs/img/coverage_vs_time_{a,b,c,d}.png from the training logs in docs/results_data.

Each figure: the trainer's evaluation coverage of every learner's run against its
training wall-clock (`safe_coverage.viz.plot_coverage_vs_time`), with the seed-777
coverage of the shielded hand-made controllers as dashed lines.

    python docs/gen_coverage_vs_time.py
"""

from __future__ import annotations

import json
from pathlib import Path

from safe_coverage.viz.curves import plot_coverage_vs_time, wall_clock

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "docs" / "results_data"

RUNS: dict[str, dict[str, str]] = {
    "a": {"MARLSP (fast)": "marlsp_a", "MADDPG (fast, no shield)": "maddpg_a",
          "IQL (fast, no shield)": "iql_a", "DAgger": "dagger_a",
          "MAPPO from DAgger": "mappo_from_dagger_a", "rule selector": "selector_a",
          "CEM (cost weights)": "cem_40min/cem_a_s0_40m",
          "CEM + motion terms": "cem_motion/cemm_a_s0_20m",
          "CEM + tour and motion terms": "cem_tour/cemt_a_s0_20m"},
    "b": {"MARLSP (fast)": "marlsp_b", "MADDPG (fast, no shield)": "maddpg_b",
          "IQL (fast, no shield)": "iql_b", "DAgger": "dagger_b",
          "CEM (cost weights)": "cem_gated_50min/cemg_b_s0_50m"},
    "c": {"MARLSP (fast)": "marlsp_c", "MADDPG (fast, no shield)": "maddpg_c",
          "IQL (fast, no shield)": "iql_c", "DAgger": "dagger_c",
          "CEM (cost weights)": "cem_40min/cem_c_s0_40m",
          "CEM + motion terms": "cem_motion/cemm_c_s0_20m",
          "CEM + tour and motion terms": "cem_tour/cemt_c_s0_20m"},
    "d": {"MARLSP (fast, paper critical edges)": "marlsp_d", "MADDPG (fast, no shield)": "maddpg_d",
          "IQL (fast, no shield)": "iql_d", "DAgger": "dagger_d",
          "CEM (cost weights)": "cem_40min/cem_d_s0_40m",
          "CEM + motion terms": "cem_motion/cemm_d_s0_20m",
          "CEM + tour and motion terms": "cem_tour/cemt_d_s0_20m"},
}
"""Per scenario: legend label -> run folder under docs/results_data."""

CONTINUES = {"MAPPO from DAgger": "DAgger", "CEM + motion terms": "CEM (cost weights)",
             "CEM + tour and motion terms": "CEM (cost weights)"}
"""A run that starts from another's final policy: drawn from where that one ended."""

CONTROLLERS = {  # legend label -> (results folder, algo)
    "greedy+shield": ("controllers_s777", "greedy+shield"),
    "hungarian+shield": ("controllers_s777", "hungarian+shield"),
    "hungarian+shield, cohesion 40, tour 2": ("controllers_tour_s777", "hungarian+shield"),
    "lookahead+shield": ("lookahead_s777", "lookahead+shield"),
    "lookahead+shield, to the episode's end, every 20": (
        "lookahead_episode_s777/plan_every20", "lookahead+shield"),
}


def coverage(folder: str, algo: str, scenario: str) -> float:
    """The seed-777 coverage of `algo` on `scenario` in `folder/table1.json`."""
    rows = json.loads((DATA / folder / "table1.json").read_text())["rows"]
    return next(r["coverage"] for r in rows if r["algo"] == algo and r["scenario"] == scenario)


def main() -> None:
    for sc, runs in RUNS.items():
        start = {label: float(wall_clock(DATA / runs[before])[1][-1]) / 60
                 for label, before in CONTINUES.items() if label in runs}
        path = plot_coverage_vs_time(
            {label: DATA / run for label, run in runs.items()},
            ROOT / "docs" / "img" / f"coverage_vs_time_{sc}.png",
            baselines={label: coverage(folder, algo, sc)
                       for label, (folder, algo) in CONTROLLERS.items()},
            start_min=start)
        print(f"wrote {path.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
