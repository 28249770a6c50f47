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
    """

    def __init__(self, num_envs: int, coverage_target: float) -> None:
        self.target = coverage_target
        z = torch.zeros(num_envs, dtype=torch.float64)
        self.reward, self.steps = z.clone(), z.clone()
        self.disconnected = torch.zeros(num_envs, dtype=torch.bool)
        self.collided = torch.zeros(num_envs, dtype=torch.bool)
        self.disconnected_steps, self.collision_steps = z.clone(), z.clone()
        self.intervened, self.correction = z.clone(), z.clone()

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
        ended: dict[str, list[float]] = {k: [] for k in (
            "coverage_rate", "episode_reward", "steps", "connectivity_episode",
            "collision_episode", "connectivity_step_rate", "collision_step_rate")}
        if iv is not None:
            ended["shield_intervention_rate"], ended["shield_correction"] = [], []
        for t in range(T):
            self.reward += reward[:, t]
            self.steps += 1
            self.disconnected |= ~conn[:, t]
            self.collided |= coll[:, t]
            self.disconnected_steps += (~conn[:, t]).double()
            self.collision_steps += coll[:, t].double()
            if iv is not None:
                self.intervened += iv[:, t]
                self.correction += corr[:, t]
            d = done[:, t]
            if d.any():
                n = self.steps[d]
                ended["coverage_rate"] += cov[d, t].tolist()
                ended["episode_reward"] += self.reward[d].tolist()
                ended["steps"] += n.tolist()
                ended["connectivity_episode"] += (~self.disconnected[d]).double().tolist()
                ended["collision_episode"] += self.collided[d].double().tolist()
                ended["connectivity_step_rate"] += (1 - self.disconnected_steps[d] / n).tolist()
                ended["collision_step_rate"] += (self.collision_steps[d] / n).tolist()
                if iv is not None:
                    ended["shield_intervention_rate"] += (self.intervened[d] / n).tolist()
                    ended["shield_correction"] += (self.correction[d] / n).tolist()
                for buf in (self.reward, self.steps, self.disconnected_steps, self.collision_steps,
                            self.intervened, self.correction):
                    buf[d] = 0
                self.disconnected[d] = False
                self.collided[d] = False
        out = {k: sum(v) / len(v) for k, v in ended.items() if v}
        out["n"] = len(ended["steps"])
        return out
