"""Cost and coverage of the lookahead planner's settings against the reactive rules and
the shipped learned policies.

Every setting is a Table I cell (`rollout_cell`): a controller behind the Table I
shield (`controller_shield`) with the setting's options, or a shipped checkpoint
(`safe_coverage/checkpoints/ALGO_SCENARIO.pt`) in its own training env (shielded for
every learned row here). All run on the same batched episodes (one env per episode,
same seed, so the same layouts), interleaved `--repeats` times in one process, so the
wall-clock times are comparable as ratios; coverage and steps are deterministic, the
wall-clock per episode is the median over the repeats. `sim steps / step` is what a
setting simulates per real env-step: `R * H / replan_every` for the planner (`R`
candidate rules, 9 by default), 0 for a reactive controller. The last column is each setting's coverage minus
the first setting's, episode by episode (the same layouts), with its 95 % half-width.

    OMP_NUM_THREADS=1 python benchmarks/bench_planner.py --scenarios a b c d --episodes 32 --repeats 3
"""

from __future__ import annotations

import argparse
import statistics
import sys

import torch
from _results import write_results

from safe_coverage.envs import make_config
from safe_coverage.evaluation.metrics import aggregate
from safe_coverage.experiments import learned_algos, rollout_cell, shipped_checkpoint
from safe_coverage.policies.candidates import default_candidates, make_candidates
from safe_coverage.policies.factory import controller_options_for, controller_shield
from safe_coverage.policies.lookahead import EPISODE

CEM_AND_SPREAD = ["cem", {"hungarian": {"cohesion": 0.0}}]
"""Two candidates: the shipped learned rule and the Hungarian rule without cohesion (the
rule the nine-rule planner switches to from its second re-plan on)."""

SETTINGS: dict[str, tuple[str, dict]] = {
    "greedy (cohesion 10)": ("greedy", {}),
    "hungarian (cohesion 10)": ("hungarian", {}),
    "hungarian (cohesion 40, tour 2)": ("hungarian", {"cohesion": 40.0, "tour": 2.0}),
    "gradient law (eq. 28)": ("gradient", {}),
    "marlsp (shipped)": ("marlsp", {}),
    "dagger (shipped)": ("dagger", {}),
    "selector (shipped)": ("selector", {}),
    "cem (shipped)": ("cem", {}),
    "lookahead H=40, every 4 (default)": ("lookahead", {"horizon": 40, "replan_every": 4}),
    "lookahead H=episode, every 20": ("lookahead", {"horizon": EPISODE, "replan_every": 20}),
    "lookahead H=episode, once": ("lookahead", {"horizon": EPISODE, "replan_every": None}),
    "lookahead H=episode, every 20, + shipped cem rule": (
        "lookahead", {"horizon": EPISODE, "replan_every": 20, "candidates": ["default", "cem"]}),
    "lookahead H=episode, every 20, cem + hungarian cohesion 0": (
        "lookahead", {"horizon": EPISODE, "replan_every": 20, "candidates": CEM_AND_SPREAD}),
    "lookahead H=episode, every 40, cem + hungarian cohesion 0": (
        "lookahead", {"horizon": EPISODE, "replan_every": 40, "candidates": CEM_AND_SPREAD}),
    "lookahead H=episode, at 20 and 60, cem + hungarian cohesion 0": (
        "lookahead", {"horizon": EPISODE, "first_plan": 20, "replan_every": 40,
                      "candidates": CEM_AND_SPREAD}),
    "lookahead H=episode, every 20, cem + hungarian cohesion 0 and 5": (
        "lookahead", {"horizon": EPISODE, "replan_every": 20,
                      "candidates": [*CEM_AND_SPREAD, {"hungarian": {"cohesion": 5.0}}]}),
    "lookahead H=episode, at 20 and 60, cem + hungarian cohesion 0 and 5": (
        "lookahead", {"horizon": EPISODE, "first_plan": 20, "replan_every": 40,
                      "candidates": [*CEM_AND_SPREAD, {"hungarian": {"cohesion": 5.0}}]}),
    "lookahead H=episode, every 20, hungarian (cohesion 40, tour 2) + hungarian cohesion 0": (
        "lookahead", {"horizon": EPISODE, "replan_every": 20,
                      "candidates": [{"hungarian": {"cohesion": 40.0, "tour": 2.0}},
                                     {"hungarian": {"cohesion": 0.0}}]}),
    "lookahead H=episode, every 20, hungarian (cohesion 40, tour 2) + hungarian cohesion 0 and 5": (
        "lookahead", {"horizon": EPISODE, "replan_every": 20,
                      "candidates": [{"hungarian": {"cohesion": 40.0, "tour": 2.0}},
                                     {"hungarian": {"cohesion": 0.0}},
                                     {"hungarian": {"cohesion": 5.0}}]}),
    "lookahead H=episode, at 40, cem + hungarian cohesion 0": (
        "lookahead", {"horizon": EPISODE, "first_plan": 40, "replan_every": 40,
                      "candidates": CEM_AND_SPREAD}),
}
"""Label -> (controller or learned algorithm, options). `replan_every=None`: once, at
step 0; `candidates` are the planner's candidate specs (`make_candidates`; `"cem"`: the
shipped `cem_SCENARIO.pt` rule, `controller_options_for`)."""


def resolve(label: str, scenario: str) -> tuple[str, dict, int]:
    """The controller name, its keyword arguments for `scenario` and its number of
    candidate rules (the planner's; 0 for the others)."""
    cfg = make_config(scenario)
    name, opts = SETTINGS[label]
    opts = dict(opts)
    if name != "lookahead":
        return name, opts, 0
    opts["replan_every"] = opts["replan_every"] or cfg.max_steps
    specs = controller_options_for(name, scenario, opts).get("candidates")
    R = len(default_candidates(cfg) if specs is None else make_candidates(specs, cfg))
    return name, opts, R


def cell_of(name: str) -> str:
    """The Table I cell that runs `name`: a learned algorithm as itself, a controller
    behind the shield."""
    return name if name in learned_algos() else f"{name}+shield"


def sim_steps_per_step(name: str, opts: dict, T: int, R: int) -> float:
    """Simulated env-steps per real env-step (the planner's extra cost; `R` rules)."""
    if name != "lookahead":
        return 0.0
    every = opts["replan_every"]
    plans = range(opts.get("first_plan", 0), T, every)
    H = [T - t if opts["horizon"] == EPISODE else opts["horizon"] for t in plans]
    return R * sum(H) / T


def run(scenario: str, name: str, opts: dict, episodes: int, seed: int
        ) -> tuple[dict, torch.Tensor, float]:
    """`(aggregate, per-episode coverage, wall s per episode)` of one setting: its Table I
    cell (`rollout_cell`), a controller with the setting's options, a learned algorithm
    from its shipped checkpoint."""
    cell = cell_of(name)
    source = ({"checkpoint": shipped_checkpoint(name, scenario)} if cell == name
              else {"controller_options": {name: opts}})
    metrics, _, _ = rollout_cell(cell, scenario, episodes=episodes, seed=seed, **source)
    return aggregate(metrics), metrics["coverage_rate"].double(), float(metrics["wall_s_per_episode"][0])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["a", "b", "c", "d"])
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--settings", nargs="+", default=list(SETTINGS), choices=list(SETTINGS))
    p.add_argument("--out", default="benchmarks/results/bench_planner.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    print("| scenario | controller | coverage | steps | sim steps / step | s / episode (median) "
          "| x first | coverage - first's (paired, 95 % CI) |")
    print("|---|---|---|---|---|---|---|---|")
    for sc in a.scenarios:
        cfg = make_config(sc)
        T = cfg.max_steps
        settings = {label: resolve(label, sc) for label in a.settings}
        walls: dict[str, list[float]] = {s: [] for s in a.settings}
        aggs: dict[str, dict] = {}
        per_episode: dict[str, torch.Tensor] = {}
        for _ in range(a.repeats):  # interleaved: every setting once per repeat
            for label, (name, opts, _) in settings.items():
                aggs[label], per_episode[label], w = run(sc, name, opts, a.episodes, a.seed)
                walls[label].append(w)
        first = a.settings[0]
        ref = statistics.median(walls[first])
        for label, (name, opts, R) in settings.items():
            med = statistics.median(walls[label])
            diff = per_episode[label] - per_episode[first]  # the same layouts: paired
            half = 1.96 * float(diff.std()) / len(diff) ** 0.5 if len(diff) > 1 else 0.0
            row = dict(scenario=sc, controller=label, coverage=aggs[label]["coverage_rate"]["mean"],
                       coverage_ci95=aggs[label]["coverage_rate"]["ci95"],
                       steps=aggs[label]["steps"]["mean"],
                       connected=aggs[label]["connectivity_episode"]["mean"],
                       collision=aggs[label]["collision_episode"]["mean"],
                       sim_steps_per_step=sim_steps_per_step(name, opts, T, R),
                       wall_s_per_episode=walls[label], wall_s_per_episode_median=med,
                       ratio_to_first=med / ref, coverage_minus_first=float(diff.mean()),
                       coverage_minus_first_ci95=half)
            rows.append(row)
            print(f"| ({sc}) | {label} | {row['coverage']:.3f} | {row['steps']:.1f} | "
                  f"{row['sim_steps_per_step']:.1f} | {med:.3f} | {med / ref:.1f} | "
                  f"{diff.mean():+.4f} ± {half:.4f} |", flush=True)
    write_results(a.out, "bench_planner.py", sys.argv[1:], rows, episodes=a.episodes,
                  seed=a.seed, repeats=a.repeats,
                  shield=controller_shield())


if __name__ == "__main__":
    main()
