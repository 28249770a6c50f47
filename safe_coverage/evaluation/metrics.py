"""The one metrics module: coverage, steps, connectivity and collision per episode.

The paper's Table I does not define its connectivity and collision columns precisely,
so both readings are reported:

* `*_step_rate` — fraction of the episode's steps (states after each action) that
  are connected / in collision;
* `connectivity_episode` — 1 if the team stayed connected at *every* step of the
  episode; `collision_episode` — 1 if any collision happened in the episode.

Table I's gradient row (connectivity 0.0 in every scenario) is only consistent with the
per-episode reading: the initial state is always connected, so a per-step rate of 0 is
impossible. `docs/coverage.md` records this; Table I is reproduced with
`connectivity_episode` and `collision_episode`.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from tqdm import tqdm

__all__ = ["episode_metrics", "aggregate", "format_mean_ci", "run_episodes", "METRIC_NAMES",
           "first_episode_end"]

METRIC_NAMES = (
    "coverage_rate",
    "completed",
    "steps",
    "connectivity_episode",
    "connectivity_step_rate",
    "collision_episode",
    "collision_step_rate",
    "episode_reward",
)


def _get(td: TensorDictBase, key):
    """`td["next", key]` if present, else `td[key]`, else `None`.

    A step's own outputs live in `"next"` (the shield's keys at the root lag one step).
    """
    key = (key,) if isinstance(key, str) else tuple(key)
    keys = td.keys(include_nested=True)
    if ("next", *key) in keys:
        return td.get(("next", *key))
    if key in keys or (len(key) == 1 and key[0] in keys):
        return td.get(key)
    return None


def first_episode_end(rollout: TensorDictBase) -> torch.Tensor:
    """Index `[B]` of the step that ends each env's first episode (last step if none)."""
    done = rollout.get(("next", "done")).reshape(rollout.shape[0], rollout.shape[1])
    T = done.shape[1]
    idx = torch.arange(T, device=done.device).expand_as(done)
    return torch.where(done, idx, torch.full_like(idx, T - 1)).amin(1)


def episode_metrics(rollout: TensorDictBase, coverage_target: float) -> dict[str, torch.Tensor]:
    """Per-episode metrics `[B]` of the *first* episode of every env in a rollout.

    Args:
        rollout: `[B, T]` tensordict from `env.rollout(..., break_when_any_done=False)`
            of a `CoverageEnv` (optionally shielded).
        coverage_target: C* of the env's config.

    Returns:
        `coverage_rate`, `completed`, `steps`, `connectivity_episode`,
        `connectivity_step_rate`, `collision_episode`, `collision_step_rate`,
        `episode_reward` (team mean of the agents' summed rewards) and, where the
        shield's keys are present, `shield_intervention_rate` (fraction of agent-steps
        the shield changed the action), `shield_correction` (mean correction norm) and
        `shield_fallback_rate`.
    """
    if rollout.batch_dims != 2:
        raise ValueError(f"rollout must have batch dims [B, T], got {tuple(rollout.shape)}")
    B, T = rollout.shape
    end = first_episode_end(rollout)  # [B]
    steps = torch.arange(T, device=end.device).expand(B, T)
    in_ep = steps <= end.unsqueeze(1)  # [B,T]
    n = in_ep.sum(1).to(torch.float64)

    def at_end(x: torch.Tensor) -> torch.Tensor:
        return x[torch.arange(B, device=x.device), end]

    nxt = rollout.get("next")
    cov = at_end(nxt.get("poi_coverage"))  # [B,M]
    connected = nxt.get("connected").reshape(B, T) | ~in_ep
    collision = nxt.get("collision").reshape(B, T) & in_ep
    reward = nxt.get(("agents", "reward")).reshape(B, T, -1).mean(-1)
    out = {
        "coverage_rate": (cov >= coverage_target).to(torch.float64).mean(-1),
        "completed": at_end(nxt.get("terminated").reshape(B, T)).to(torch.float64),
        "steps": (end + 1).to(torch.float64),
        "connectivity_episode": connected.all(1).to(torch.float64),
        "connectivity_step_rate": ((connected & in_ep).sum(1) / n).to(torch.float64),
        "collision_episode": collision.any(1).to(torch.float64),
        "collision_step_rate": (collision.sum(1) / n).to(torch.float64),
        "episode_reward": (reward * in_ep).sum(1).to(torch.float64),
    }
    intervened = _get(rollout, ("agents", "shield_intervened"))
    if intervened is not None:
        iv = intervened.reshape(B, T, -1).to(torch.float64)
        out["shield_intervention_rate"] = (iv * in_ep.unsqueeze(-1)).sum((1, 2)) / (n * iv.shape[-1])
        corr = _get(rollout, ("agents", "shield_correction")).reshape(B, T, -1).to(torch.float64)
        out["shield_correction"] = (corr * in_ep.unsqueeze(-1)).sum((1, 2)) / (n * corr.shape[-1])
    fallback = _get(rollout, "shield_fallback")
    if fallback is not None:
        fb = fallback.reshape(B, T).to(torch.float64)
        out["shield_fallback_rate"] = (fb * in_ep).sum(1) / n
    return out


def aggregate(metrics: dict[str, torch.Tensor]) -> dict[str, dict[str, float]]:
    """Mean, standard deviation and the 95% confidence half-width of every metric.

    The half-width is `1.96 * std / sqrt(n)` (normal approximation; exact enough for
    the paper's 100 episodes). With a single episode the spread is unknown: `std` and
    `ci95` are `None`.
    """
    out = {}
    for name, v in metrics.items():
        v = v.detach().to(torch.float64).cpu()
        k = v.numel()
        std = float(v.std(unbiased=True)) if k > 1 else None
        out[name] = {
            "mean": float(v.mean()),
            "std": std,
            "ci95": 1.96 * std / math.sqrt(k) if std is not None else None,
            "n": k,
        }
    return out


def format_mean_ci(agg: dict[str, float | None], digits: int = 3) -> str:
    """`"mean ± ci95"` of one `aggregate` entry; the mean alone (and `n=1`) when the
    spread is unknown."""
    if agg.get("ci95") is None:
        return f"{agg['mean']:.{digits}f} (n={agg.get('n', 1)})"
    return f"{agg['mean']:.{digits}f} ± {agg['ci95']:.{digits}f}"


def run_episodes(
    env: EnvBase,
    policy: Callable | None,
    *,
    max_steps: int | None = None,
    coverage_target: float | None = None,
    deterministic: bool = True,
    progress: str | None = None,
) -> tuple[dict[str, torch.Tensor], TensorDictBase]:
    """Roll out one episode per batch entry of `env` and compute `episode_metrics`.

    Every rollout of a batch of evaluation episodes (the command line's `rollout` and
    `demo`, the Table I cells, the trainer's evaluation) runs through this function.

    Args:
        env: a (possibly transformed) coverage env with `config`.
        policy: a TensorDict policy (`None`: random actions).
        max_steps: rollout length (default: the env's `max_steps`).
        coverage_target: C* (default: from the env's config).
        deterministic: evaluate with `ExplorationType.DETERMINISTIC` (else `RANDOM`).
        progress: a label: show a progress bar of the steps under it, on a terminal
            only (none in a captured log); `None`: no bar.

    Returns:
        `(metrics, rollout)`.
    """
    cfg = getattr(env, "config", None)
    if cfg is None and hasattr(env, "base_env"):
        cfg = env.base_env.config
    steps = max_steps or cfg.max_steps
    target = coverage_target if coverage_target is not None else cfg.coverage_target
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    # disable=None: a bar on a terminal only; disable=True: none at all
    with tqdm(total=steps, desc=progress, disable=True if progress is None else None) as bar:
        with torch.no_grad(), set_exploration_type(mode):
            rollout = env.rollout(steps, policy, break_when_any_done=False,
                                  callback=lambda env_, td: bar.update(1))
        bar.update(rollout.shape[1] - bar.n)  # the callback runs between steps, not after the last
    return episode_metrics(rollout, target), rollout
