"""How sharply the best assignment rule of an episode depends on its start state.

Each of the lookahead planner's nine rules (`default_candidates`) runs every episode to
its end behind the Table I shield, from the seed's start states and again with every
UAV's start position moved by Gaussian noise of `eps` metres (per axis). Per episode,
the best rule is the one of highest coverage - 1e-3 * steps (what the planner with
`horizon="episode"` and one re-plan picks). Reported per scenario and `eps`:

- `oracle`: the coverage of each episode's best rule (unperturbed start), the most a
  one-rule-per-episode selector can reach; `best single rule`: the best rule for all;
- `transfer`: the coverage, from the perturbed start, of the rule that was best from
  the unperturbed one: if it stays at `oracle`, the choice is a smooth function of the
  start state (learnable from it); if it falls to `best single rule`, knowing the start
  state to within `eps` is worth nothing;
- `same best rule`: how often the two starts have the same best rule, and the
  correlation of the rules' per-episode advantages (coverage minus the episode's mean
  over rules) between the two.

    OMP_NUM_THREADS=1 python benchmarks/bench_rule_sensitivity.py --scenarios a b c d --episodes 100 --eps 0.01 0.03 0.1
"""

from __future__ import annotations

import argparse
import sys

import torch
from _results import write_results
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.evaluation.metrics import episode_metrics
from safe_coverage.policies.candidates import default_candidates
from safe_coverage.policies.factory import controller_shield
from safe_coverage.shield import CBFShield


def outcomes(scenario: str, episodes: int, seed: int, shift: torch.Tensor | None
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Coverage and steps `[R, episodes]` of every rule, the start positions moved by `shift`."""
    cfg = make_config(scenario)
    cov, steps = [], []
    for rule in default_candidates(cfg):
        base = CoverageEnv(cfg, num_envs=episodes, seed=seed)
        env = TransformedEnv(base, CBFShield.for_env(base, **controller_shield()))
        td = env.reset()
        if shift is not None:
            td.update(base.set_state(position=base.get_state()["position"] + shift))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            ro = env.rollout(cfg.max_steps, rule, auto_reset=False, tensordict=td,
                             break_when_any_done=False)
        m = episode_metrics(ro, cfg.coverage_target)
        cov.append(m["coverage_rate"].double())
        steps.append(m["steps"].double())
    return torch.stack(cov), torch.stack(steps)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["a", "b", "c", "d"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=777)
    p.add_argument("--eps", type=float, nargs="+", default=[0.01, 0.03, 0.1])
    p.add_argument("--noise-seed", type=int, default=99)
    p.add_argument("--out", default="benchmarks/results/bench_rule_sensitivity.json")
    a = p.parse_args()
    torch.set_num_threads(1)
    rows = []
    print("| scenario | eps [m] | best single rule | oracle | transfer | same best rule | advantage corr. |")
    print("|---|---|---|---|---|---|---|")
    for sc in a.scenarios:
        c0, s0 = outcomes(sc, a.episodes, a.seed, None)
        b0 = (c0 - 1e-3 * s0).argmax(0)
        ep = torch.arange(a.episodes)
        n = make_config(sc).n_agents
        for eps in a.eps:
            g = torch.Generator().manual_seed(a.noise_seed)
            shift = eps * torch.randn(a.episodes, n, 2, generator=g)
            c1, s1 = outcomes(sc, a.episodes, a.seed, shift)
            b1 = (c1 - 1e-3 * s1).argmax(0)
            adv0, adv1 = c0 - c0.mean(0), c1 - c1.mean(0)
            row = dict(scenario=sc, eps=eps, best_single_rule=float(c0.mean(1).max()),
                       best_single_rule_perturbed=float(c1.mean(1).max()),
                       oracle=float(c0[b0, ep].mean()), oracle_perturbed=float(c1[b1, ep].mean()),
                       transfer=float(c1[b0, ep].mean()), same_best_rule=float((b0 == b1).double().mean()),
                       advantage_corr=float(torch.corrcoef(torch.stack([adv0.flatten(), adv1.flatten()]))[0, 1]))
            rows.append(row)
            print(f"| ({sc}) | {eps:g} | {row['best_single_rule']:.3f} | {row['oracle']:.3f} | "
                  f"{row['transfer']:.3f} | {row['same_best_rule']:.2f} | {row['advantage_corr']:.2f} |",
                  flush=True)
    write_results(a.out, "bench_rule_sensitivity.py", sys.argv[1:], rows, episodes=a.episodes,
                  seed=a.seed, noise_seed=a.noise_seed, rules=len(default_candidates(make_config("a"))),
                  shield=controller_shield())


if __name__ == "__main__":
    main()
