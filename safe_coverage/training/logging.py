"""Run logging (TorchRL's TensorBoard and CSV loggers) and per-episode training metrics."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDictBase

__all__ = ["RunLogger", "EpisodeTracker", "CSV_HEADER"]


CSV_HEADER = "frames,value"
"""First line of every scalar's CSV file (`csv/scalars/NAME.csv`): columns frames, value."""


class RunLogger:
    """Writes every scalar to TensorBoard and CSV through TorchRL's loggers.

    TorchRL's CSVLogger appends `step,value` lines to `csv/scalars/NAME.csv`; this
    logger starts every new file with the header `CSV_HEADER`.
    """

    def __init__(self, logdir: str | Path) -> None:
        from torchrl.record.loggers.csv import CSVLogger

        logdir = Path(logdir)
        self.csv_dir = logdir / "csv" / "scalars"
        self._headed: set[str] = set()
        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(logdir))]
        try:
            from torchrl.record.loggers.tensorboard import TensorboardLogger

            self.loggers.append(TensorboardLogger(exp_name="tensorboard", log_dir=str(logdir)))
        except Exception as exc:  # tensorboard missing: CSV still works
            self.tensorboard_error = str(exc)

    def log(self, row: dict[str, float], step: int) -> None:
        for name, value in row.items():
            if name not in self._headed:
                f = self.csv_dir / f"{name}.csv"
                if not f.is_file() or f.stat().st_size == 0:  # a resumed run keeps its file
                    f.parent.mkdir(parents=True, exist_ok=True)
                    f.write_text(CSV_HEADER + "\n")
                self._headed.add(name)
            for lg in self.loggers:
                lg.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for lg in self.loggers:
            exp = getattr(lg, "experiment", None)
            for meth in ("flush", "close"):
                if hasattr(exp, meth):
                    getattr(exp, meth)()


class EpisodeTracker:
    """Accumulates per-env episode statistics across collected batches.

    For every episode that ends in a batch it reports the curves of Fig. 5 and 6:
    coverage rate, episode reward, steps, connectivity (connected at every step) and
    collision (any collision), plus the shield's intervention rate and correction norm
    when the shield's keys are present.

    An episode in flight is found again in the next batch by its row and TorchRL's
    trajectory id `("collector", "traj_ids")`, so batches from several collector
    workers, in any order (`multi_async`), are tracked correctly; a batch without
    trajectory ids is matched by row only (one env stream).
    """

    _FIELDS = ("reward", "steps", "disconnected", "collided", "disconnected_steps",
               "collision_steps", "intervened", "correction")

    def __init__(self, coverage_target: float) -> None:
        self.target = coverage_target
        self._open: dict[tuple[int, int] | int, torch.Tensor] = {}  # key -> [fields]

    @staticmethod
    def _keys(batch: TensorDictBase, t: int) -> list[tuple[int, int] | int]:
        ids = batch.get(("collector", "traj_ids"), None)
        if ids is None:
            return list(range(batch.shape[0]))
        return [(b, i) for b, i in enumerate(ids[:, t].tolist())]

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        nxt = batch.get("next")
        B, T = batch.shape
        reward = nxt.get(("agents", "reward")).reshape(B, T, -1).mean(-1).double().cpu()
        done = nxt.get("done").reshape(B, T).cpu()
        conn = nxt.get("connected").reshape(B, T).cpu()
        coll = nxt.get("collision").reshape(B, T).cpu()
        cov = (nxt.get("poi_coverage") >= self.target).double().mean(-1).cpu()
        keys = nxt.keys(include_nested=True)
        iv = nxt.get(("agents", "shield_intervened")).reshape(B, T, -1).double().mean(-1).cpu() \
            if ("agents", "shield_intervened") in keys else None
        corr = nxt.get(("agents", "shield_correction")).reshape(B, T, -1).double().mean(-1).cpu() \
            if ("agents", "shield_correction") in keys else None
        zero = torch.zeros(len(self._FIELDS), dtype=torch.float64)
        acc = torch.stack([self._open.pop(k, zero) for k in self._keys(batch, 0)])
        (reward_sum, steps, disconnected, collided, disconnected_steps, collision_steps,
         intervened, correction) = acc.unbind(-1)  # views: updated in place
        ended: dict[str, list[float]] = {k: [] for k in (
            "coverage_rate", "episode_reward", "steps", "connectivity_episode",
            "collision_episode", "connectivity_step_rate", "collision_step_rate")}
        if iv is not None:
            ended["shield_intervention_rate"], ended["shield_correction"] = [], []
        for t in range(T):
            reward_sum += reward[:, t]
            steps += 1
            disconnected.copy_(torch.maximum(disconnected, (~conn[:, t]).double()))
            collided.copy_(torch.maximum(collided, coll[:, t].double()))
            disconnected_steps += (~conn[:, t]).double()
            collision_steps += coll[:, t].double()
            if iv is not None:
                intervened += iv[:, t]
                correction += corr[:, t]
            d = done[:, t]
            if d.any():
                n = steps[d]
                ended["coverage_rate"] += cov[d, t].tolist()
                ended["episode_reward"] += reward_sum[d].tolist()
                ended["steps"] += n.tolist()
                ended["connectivity_episode"] += (1 - disconnected[d]).tolist()
                ended["collision_episode"] += collided[d].tolist()
                ended["connectivity_step_rate"] += (1 - disconnected_steps[d] / n).tolist()
                ended["collision_step_rate"] += (collision_steps[d] / n).tolist()
                if iv is not None:
                    ended["shield_intervention_rate"] += (intervened[d] / n).tolist()
                    ended["shield_correction"] += (correction[d] / n).tolist()
                acc[d] = 0
        for b, k in enumerate(self._keys(batch, T - 1)):
            if not done[b, T - 1]:  # an episode still in flight
                self._open[k] = acc[b].clone()
        out = {k: sum(v) / len(v) for k, v in ended.items() if v}
        out["n"] = len(ended["steps"])
        return out
