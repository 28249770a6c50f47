"""The training loop: TorchRL collector -> the algorithm's buffer -> its updates, with
logging, periodic evaluation, atomic checkpoints and exact resume of counters.

The loop is the same for every algorithm: it asks the run's
[`Algorithm`][safe_coverage.algorithms.Algorithm] to turn each collected batch into
training samples (`process_batch`), to store them (a replay buffer, or only the current
batch for an on-policy algorithm) and to update (`ready`, `update`)."""

from __future__ import annotations

import functools
import json
import random
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.collectors import AsyncCollector, Collector, MultiAsyncCollector, MultiSyncCollector
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.envs.utils import ExplorationType

from ..algorithms import get_algorithm
from ..algorithms.marlsp import SAFE_KEY
from ..envs import CoverageEnv, make_config
from ..evaluation import aggregate, run_episodes
from .checkpoint import (
    CheckpointError,
    git_commit,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from .config import TrainConfig, TrainConfigError
from .distributed import (
    check_main_guard,
    checked_batches,
    make_worker_env,
    push_weights,
    ray_missing,
    start_ray,
    worker_seeds,
)
from .logging import EpisodeTracker, RunLogger

__all__ = ["SAFE_KEY", "Trainer", "is_run_folder", "load_policy_weights", "make_env"]

_POLICY_FIELDS = ("algo", "hidden", "depth", "share_params", "actor_output")


def is_run_folder(path: str | Path) -> bool:
    """Whether `path` holds a training run (its `config.json` or `checkpoints/`)."""
    path = Path(path)
    return (path / "config.json").is_file() or (path / "checkpoints").is_dir()


def make_env(cfg: TrainConfig, *, num_envs: int | None = None, seed: int | None = None) -> EnvBase:
    """The training (or evaluation) env of `cfg`: the coverage env, behind the CBF shield
    of `cfg.shield_spec()` when the algorithm acts through it (`Algorithm.shielded(cfg)`)."""
    algo = get_algorithm(cfg.algo)
    overrides = dict(cfg.env_overrides)
    discrete = algo.supports_discrete_actions() and not algo.supports_continuous_actions()
    shielded = algo.shielded(cfg)
    if discrete and not shielded:
        overrides["action_type"] = "discrete"
    env_cfg = make_config(cfg.scenario, **overrides)
    base = CoverageEnv(env_cfg, num_envs=num_envs or cfg.num_envs, device=cfg.device,
                       seed=cfg.seed if seed is None else seed)
    if not shielded:
        return base
    from ..shield import shielded_env

    env = shielded_env(base, cfg.shield_spec())
    if discrete:  # indices -> accelerations, which the shield then filters
        from ..envs import DiscreteActions

        env.append_transform(DiscreteActions(base.action_table))
    return env


def load_policy_weights(policy: torch.nn.Module, path: str | Path) -> None:
    """Load only the policy weights of the checkpoint at `path` (`init_policy_from`).

    The checkpoint may be a full training checkpoint or a slim (shipped, imitation) one;
    critics, optimisers and counters are not touched.

    Raises:
        TrainConfigError: the file is not a usable checkpoint, holds no policy, or its
            policy's architecture differs from `policy`'s (the message names
            `TrainConfig.init_policy_from` and the checkpoint's network fields).
    """
    where = f"TrainConfig.init_policy_from={str(path)!r}"
    try:
        data = load_checkpoint(path)
    except CheckpointError as exc:
        raise TrainConfigError(f"{where}: {exc}") from exc
    if "policy" not in data:
        raise TrainConfigError(f"{where}: the checkpoint holds no policy weights")
    try:
        policy.load_state_dict(data["policy"])
    except (RuntimeError, ValueError, KeyError) as exc:
        stored = {k: data.get("config", {}).get(k) for k in _POLICY_FIELDS}
        raise TrainConfigError(
            f"{where}: the checkpoint's policy does not fit this run's (hidden, depth, "
            f"share_params, actor_output and the observation size must match; the "
            f"checkpoint was made with {stored}): {exc}"
        ) from exc


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


class Trainer:
    """Train one algorithm on one scenario as configured by a `TrainConfig`.

    Examples:
        >>> cfg = load_config("fast", {"total_frames": 2048, "logdir": "runs/tiny"})  # doctest: +SKIP
        >>> Trainer(cfg).train()  # doctest: +SKIP
    """

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        if cfg.collector == "ray" and (missing := ray_missing()) is not None:
            raise TrainConfigError(f"TrainConfig.collector='ray': {missing}")
        self.logdir = Path(cfg.logdir)
        if cfg.num_threads:
            torch.set_num_threads(cfg.num_threads)
        _seed_everything(cfg.seed)
        self.env = make_env(cfg)
        self.env_config = self._base(self.env).config
        self.algorithm = get_algorithm(cfg.algo)(self.env, cfg)
        self.parts = self.algorithm.parts
        if cfg.init_policy_from is not None:
            load_policy_weights(self.parts.policy, cfg.init_policy_from)
        self.buffer = self.algorithm.make_buffer()
        self.counters = {"frames": 0, "updates": 0, "iterations": 0, "episodes": 0}
        self._resumed: dict[str, Any] | None = None  # a loaded checkpoint until it resumes
        self._eval_env: EnvBase | None = None
        self.history: list[dict[str, float]] = []

    @staticmethod
    def _base(env: EnvBase) -> CoverageEnv:
        return env.base_env if isinstance(env, TransformedEnv) else env

    # ------------------------------------------------------------------ checkpoints
    def state(self) -> dict[str, Any]:
        p = self.parts
        return {
            "config": self.cfg.to_dict(),
            "env_config": self.env_config.to_dict(),
            "algo": self.cfg.algo,
            "policy": p.policy.state_dict(),
            "loss": p.loss.state_dict(),
            "exploration": p.exploration_module.state_dict(),
            "optimizers": {k: o.state_dict() for k, o in p.optimizers.items()},
            "counters": dict(self.counters),
            "rng": rng_state(),
            "env_generator": self._base(self.env)._generator.get_state(),
            "rollout": self._rollout_state(),
            "git_commit": git_commit(),
        }

    def _rollout_state(self) -> dict[str, Any] | None:
        """Where the sync collector stands between two batches: the env's true state
        (episodes in flight) and the collector's carried tensordict (the next step's
        input). `None` before the first collector, or when the envs live in workers."""
        carrier = getattr(self, "_carrier", None)
        if carrier is None:
            return None
        return {"env_state": self._base(self.env).get_state().to_dict(),
                "carrier": {k: v.clone() for k, v in carrier.flatten_keys("/").items()}}

    def _hold_carrier(self, batch: TensorDictBase) -> None:
        """The sync collector's `post_collect_hook`: keep its carried tensordict (the
        next step's input), which outlives the collector's shutdown here."""
        self._carrier = self._collector._carrier

    def _restore_streams(self, collector: Collector | None = None) -> None:
        """Put back the loaded checkpoint's RNG states, env generator and (with the sync
        `collector` that will continue the run) the env's state and the carried
        tensordict; a collector's construction resets the env, so it is called again
        once the collector exists."""
        data = self._resumed
        if data is None:
            return
        rollout = data.get("rollout")
        if collector is not None:
            if rollout is not None:
                self._base(self.env).set_state(**rollout["env_state"])
                for key, value in rollout["carrier"].items():
                    collector._carrier.set(tuple(key.split("/")), value.clone())
            self._resumed = None
        set_rng_state(data["rng"])
        self._base(self.env)._generator.set_state(data["env_generator"])

    def save(self, name: str = "last.pt") -> Path:
        """Write the checkpoint `checkpoints/name` (atomically); with
        `save_replay_buffer` first the buffer, into `checkpoints/replay_buffer_<frames>`
        (written under a temporary name, then renamed), which the checkpoint names: a
        run killed at any moment leaves a checkpoint and the buffer of the same step.
        Older buffers are deleted once the checkpoint that replaces them is written."""
        folder = self.logdir / "checkpoints"
        state = self.state()
        if self.cfg.save_replay_buffer:
            buffer_name = f"replay_buffer_{self.counters['frames']:012d}"
            target = folder / buffer_name
            if not target.is_dir():
                tmp = folder / f"{buffer_name}.tmp"
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                self.buffer.dumps(tmp)
                tmp.rename(target)
            state["replay_buffer"] = buffer_name
        path = save_checkpoint(folder / name, state)
        if self.cfg.save_replay_buffer:
            for old in folder.glob("replay_buffer*"):
                if old.name != state["replay_buffer"]:
                    shutil.rmtree(old, ignore_errors=True)
        return path

    def load(self, path: str | Path) -> None:
        """Restore a checkpoint of the *same* run configuration (algo, scenario, sizes)."""
        expect = {k: getattr(self.cfg, k) for k in ("algo", "scenario", "hidden", "depth",
                                                    "share_params", "num_envs")}
        data = load_checkpoint(path, expect=expect)
        p = self.parts
        try:
            p.loss.load_state_dict(data["loss"])
            p.policy.load_state_dict(data["policy"])
            p.exploration_module.load_state_dict(data["exploration"])
            for k, o in p.optimizers.items():
                o.load_state_dict(data["optimizers"][k])
        except (RuntimeError, KeyError) as exc:
            raise CheckpointError(f"checkpoint {path} does not fit this model: {exc}") from exc
        self.counters = dict(data["counters"])
        self._resumed = data
        self._restore_streams()
        if self.cfg.save_replay_buffer:
            rb = Path(path).parent / data.get("replay_buffer", "replay_buffer")
            if rb.is_dir():
                self.buffer.loads(rb)
            elif "replay_buffer" in data:
                raise CheckpointError(
                    f"checkpoint {path} names its replay buffer {rb.name}, which is missing; "
                    "resume without TrainConfig.save_replay_buffer to start an empty buffer")

    # ------------------------------------------------------------------ data
    def process_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """Collected `[B, T]` batch -> training samples (the algorithm's `process_batch`)."""
        return self.algorithm.process_batch(batch)

    def update(self) -> dict[str, float]:
        """One round of the algorithm's gradient steps; returns the mean of each loss."""
        return self.algorithm.update(self.buffer, self.counters)

    # ------------------------------------------------------------------ evaluation
    def evaluate(self) -> dict[str, float]:
        """Deterministic episodes on fixed seeds (the same layouts at every evaluation)."""
        if self._eval_env is None:
            self._eval_env = make_env(self.cfg, num_envs=self.cfg.eval_episodes,
                                      seed=self.cfg.eval_seed)
        self._eval_env.set_seed(self.cfg.eval_seed)
        metrics, _ = run_episodes(self._eval_env, self.parts.policy, deterministic=True)
        return {k: v["mean"] for k, v in aggregate(metrics).items()}

    # ------------------------------------------------------------------ loop
    def make_collector(self, total_frames: int):
        """The training collector (`TrainConfig.collector`) for `total_frames` more frames.

        `"sync"` steps `self.env` in this process. The others step envs in worker
        processes (`safe_coverage.training.distributed`), each built from the run's config
        by `make_worker_env` with one torch thread and its own seed from
        `worker_seeds(seed, iterations, n)` (a resumed run draws new layouts):

        - `"async"`: TorchRL's `AsyncCollector`, one worker that keeps collecting while
          this process updates;
        - `"multi_sync"`: `MultiSyncCollector`, `num_workers` workers, each batch the
          concatenation of `frames_per_batch / num_workers` frames of every worker;
        - `"multi_async"`: `MultiAsyncCollector`, `num_workers` workers, each batch the
          `frames_per_batch` frames of the first worker ready;
        - `"ray"`: `RayCollector(sync=True)`, `num_workers` Ray actors on the cluster at
          `ray_address` (`None`: a local one), batches as `"multi_sync"`.

        Local workers share the policy's parameters and buffers (the annealed noise scale
        included) with this process through TorchRL's shared-memory weight-sync scheme,
        so they act with the current weights (an async batch can span an update); Ray
        actors get them through `RayWeightSyncScheme`. `update_policy_weights_()` is
        called after every round of updates, as TorchRL's loop does.

        Raises:
            CollectorError: local workers would be spawned from an unguarded main script
                (`check_main_guard`), or the Ray cluster has too few CPUs.
        """
        cfg = self.cfg
        # a collector runs whole batches: it collects up to the next multiple of
        # frames_per_batch anyway, so ask for that (and spare the user TorchRL's warning)
        whole = -(-total_frames // cfg.frames_per_batch) * cfg.frames_per_batch
        kwargs = dict(
            frames_per_batch=cfg.frames_per_batch, total_frames=whole, device=cfg.device,
            init_random_frames=(0 if self.algorithm.on_policy()
                                else max(0, cfg.init_random_frames - self.counters["frames"])),
            exploration_type=ExplorationType.RANDOM,
            **self.algorithm.collector_options(),
        )
        policy = self.parts.exploration_policy
        if cfg.collector == "sync":
            self._collector = Collector(self.env, policy, post_collect_hook=self._hold_carrier,
                                        auto_register_policy_transforms=True, **kwargs)
            self._restore_streams(self._collector)
            return self._collector
        self._restore_streams()
        self._resumed, self._carrier = None, None
        n = 1 if cfg.collector == "async" else cfg.num_workers
        env_fns = [functools.partial(make_worker_env, cfg, seed=s)
                   for s in worker_seeds(cfg.seed, self.counters["iterations"], n)]
        if cfg.collector == "ray":
            from torchrl.collectors.distributed import RayCollector

            start_ray(cfg.ray_address, n)
            collector = RayCollector(
                env_fns, policy, collector_class=Collector, sync=True,
                remote_configs={"num_cpus": 1},
                collector_kwargs={"auto_register_policy_transforms": True}, **kwargs,
            )
            collector.update_policy_weights_()  # sets up the weight-sync group
        else:
            check_main_guard(f"TrainConfig.collector={cfg.collector!r}")
            local = {"async": AsyncCollector, "multi_sync": MultiSyncCollector,
                     "multi_async": MultiAsyncCollector}[cfg.collector]
            if local is MultiSyncCollector:
                kwargs["cat_results"] = 0  # [workers * B, T], one row per env
            collector = local(env_fns[0] if local is AsyncCollector else env_fns, policy,
                              num_sub_threads=1, auto_register_policy_transforms=True,
                              **kwargs)
        self._collector = collector
        return collector

    def _progress_bar(self):
        """The bar of the budget that ends the run: seconds of `time_budget_s` when it is
        set (frames then show in the bar's text), else frames up to `total_frames`."""
        from tqdm import tqdm

        cfg = self.cfg
        if cfg.time_budget_s is not None:
            return tqdm(total=float(cfg.time_budget_s), unit="s", desc=f"{cfg.algo} (time budget)",
                        dynamic_ncols=True, bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} s "
                        "[{elapsed}<{remaining}{postfix}]")
        return tqdm(total=cfg.total_frames, initial=self.counters["frames"], desc=cfg.algo,
                    dynamic_ncols=True)

    def train(self, resume: bool = False) -> dict[str, Any]:
        """Train into `cfg.logdir` until `total_frames` (or `time_budget_s`).

        Args:
            resume: continue the run in `cfg.logdir` from its `checkpoints/last.pt`.

        Raises:
            FileExistsError: `cfg.logdir` already holds a run (`config.json` or
                `checkpoints/`) and `resume` is False: a run never writes over another.
        """
        cfg, p = self.cfg, self.parts
        if not resume and is_run_folder(self.logdir):
            raise FileExistsError(
                f"TrainConfig.logdir={str(self.logdir)!r} already holds a run; pass "
                "train(resume=True) to continue it, or another logdir (the command line's "
                "--overwrite deletes it first)")
        self.logdir.mkdir(parents=True, exist_ok=True)
        if resume:
            last = self.logdir / "checkpoints" / "last.pt"
            self.load(last)
        (self.logdir / "config.json").write_text(json.dumps(
            {"train": cfg.to_dict(), "env": self.env_config.to_dict(), "git_commit": git_commit()},
            indent=2))
        logger = RunLogger(self.logdir)
        remaining = cfg.total_frames - self.counters["frames"]
        if remaining <= 0:
            return {"counters": self.counters, "history": self.history}
        collector = self.make_collector(remaining)
        what = f"TrainConfig.collector={cfg.collector!r}"
        tracker = EpisodeTracker(self.env_config.coverage_target)
        bar = self._progress_bar() if cfg.progress_bar else None
        next_eval = (self.counters["frames"] // cfg.eval_every_frames + 1) * cfg.eval_every_frames
        next_ckpt = (self.counters["frames"] // cfg.checkpoint_every_frames + 1) * cfg.checkpoint_every_frames
        t_start, last = time.perf_counter(), {}
        t_begin = t_start
        try:
            for batch in checked_batches(collector, what):
                t0 = time.perf_counter()
                frames = batch.numel()
                self.counters["frames"] += frames
                self.counters["iterations"] += 1
                episodes = tracker.update(batch)
                self.counters["episodes"] += episodes.get("n", 0)
                self.algorithm.store(self.buffer, self.process_batch(batch))
                losses = {}
                if self.algorithm.ready(self.counters["frames"], self.buffer):
                    losses = self.update()
                p.exploration_module.step(frames)
                push_weights(collector, what)
                step = self.counters["frames"]
                out_of_time = (cfg.time_budget_s is not None
                               and time.perf_counter() - t_begin >= cfg.time_budget_s)
                row = {f"train/{k}": v for k, v in episodes.items() if k != "n"}
                row.update({f"loss/{k}": v for k, v in losses.items()})
                now = time.perf_counter()
                row["time/fps"] = frames / max(now - t_start, 1e-9)  # collection + updates
                row["time/update_s"] = now - t0
                t_start = now
                if step >= next_eval or step >= cfg.total_frames or out_of_time:
                    row.update({f"eval/{k}": v for k, v in self.evaluate().items()})
                    next_eval += cfg.eval_every_frames
                logger.log(row, step)
                if row:
                    last.update(row)
                    self.history.append({"frames": step, **row})
                if bar is not None:
                    bar.update(time.perf_counter() - t_begin - bar.n if bar.unit == "s"
                               else frames)
                    show = {k.split("/")[-1]: f"{v:.3g}" for k, v in last.items()
                            if k in ("train/coverage_rate", "train/collision_episode",
                                     "eval/coverage_rate", "loss/loss_value", "loss/loss",
                                     "loss/loss_critic")}
                    if bar.unit == "s":  # the time budget's bar: the frames in its text
                        show["frames"] = f"{step:.3g}/{cfg.total_frames:.3g}"
                    bar.set_postfix(show)
                if step >= next_ckpt:
                    self.save("last.pt")
                    next_ckpt += cfg.checkpoint_every_frames
                if out_of_time:
                    break
        finally:
            collector.shutdown()
            if bar is not None:
                bar.close()
        self.save("last.pt")
        self.save("final.pt")
        logger.close()
        return {"counters": self.counters, "history": self.history, "last": last}
