"""Collection in worker processes: TorchRL's multi-process collectors and its Ray collector.

The runs are tiny (a few hundred frames, 16-unit networks, the default shield backend);
most of their time is the workers' start (each imports torch and the package).
"""

from __future__ import annotations

import ast
import os
import signal
import subprocess
import sys
import textwrap

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from safe_coverage.training import TrainConfigError, Trainer, load_checkpoint, load_config
from safe_coverage.training.distributed import (
    RAY_INSTALL,
    WORKER_SEED_STRIDE,
    CollectorError,
    _guarded,
    make_worker_env,
    worker_seeds,
)
from safe_coverage.training.logging import EpisodeTracker

TINY = {
    "num_envs": 4, "frames_per_batch": 64, "total_frames": 128, "init_random_frames": 0,
    "batch_size": 32, "updates_per_batch": 2, "hidden": 16, "buffer_size": 2048,
    "eval_every_frames": 10_000, "eval_episodes": 2, "checkpoint_every_frames": 64,
    "progress_bar": False, "env_overrides": {"max_steps": 12}, "num_workers": 2,
    "sigma_init": 0.0, "sigma_end": 0.0, "lr_actor": 1e-2,
}

try:
    import ray  # noqa: F401

    HAVE_RAY = True
except ImportError:
    HAVE_RAY = False
needs_ray = pytest.mark.skipif(not HAVE_RAY, reason=f"Ray is not installed ({RAY_INSTALL})")


def tiny(tmp_path, collector, **kw):
    return load_config("fast", {**TINY, "algo": "marlsp", "collector": collector,
                                "logdir": str(tmp_path / collector), **kw})


def first_layouts(cfg, iterations=0):
    """The PoI layout each worker's env starts with (its seed decides it)."""
    return [make_worker_env(cfg, seed=s).reset()["poi_position"]
            for s in worker_seeds(cfg.seed, iterations, cfg.num_workers)]


def acts_like(policy, batch):
    """The batch's nominal actions are `policy`'s deterministic ones (zero noise)."""
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        obs = batch.select(("agents", "observation"), ("agents", "velocity")).clone()
        act = policy(obs)["agents", "action"]
    return torch.allclose(act, batch["agents", "action"], atol=1e-5)


def spying(trainer, on_batch):
    """Call `on_batch(trainer, batch)` on every collected batch before it is stored."""
    orig = trainer.process_batch

    def spy(batch):
        on_batch(trainer, batch)
        return orig(batch)

    trainer.process_batch = spy


# ---------------------------------------------------------------------- no workers
def test_worker_seeds_are_distinct_across_workers_and_resumes():
    seeds = [s for it in range(0, 50, 7) for s in worker_seeds(3, it, 4)]
    assert len(set(seeds)) == len(seeds)
    assert worker_seeds(3, 5, 2) == [8, 8 + WORKER_SEED_STRIDE]


def test_each_workers_env_starts_from_its_own_layout(tmp_path):
    """The workers' envs are seeded apart: no two start from the same PoI layout (the
    multi-worker tests build their expected layouts with `first_layouts`, which would
    also agree with workers that all share the run's seed)."""
    cfg = tiny(tmp_path, "multi_sync", num_workers=4)
    starts = first_layouts(cfg)
    assert all(not torch.equal(starts[a], starts[b]) for a in range(4) for b in range(a + 1, 4))
    assert torch.equal(starts[0], make_worker_env(cfg, seed=cfg.seed).reset()["poi_position"])


@pytest.mark.parametrize(("over", "field"), [
    ({"collector": "threads"}, "collector"),
    ({"collector": "multi_async", "num_workers": 0}, "num_workers"),
    ({"collector": "multi_sync", "num_workers": 3}, "frames_per_batch"),
    ({"collector": "ray", "num_workers": 3}, "frames_per_batch"),
    ({"collector": "ray", "ray_address": "  "}, "ray_address"),
])
def test_bad_collector_settings_name_the_field(tmp_path, over, field):
    with pytest.raises(TrainConfigError, match=f"TrainConfig.{field}=|{field}"):
        load_config("fast", {**TINY, "logdir": str(tmp_path), **over})


def test_missing_ray_names_the_extra(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    with pytest.raises(TrainConfigError, match=r'collector=.ray.*pip install "safe-coverage\[ray\]"'):
        Trainer(tiny(tmp_path, "ray"))


def test_main_guard_detection():
    src = textwrap.dedent("""\
        import x
        x.train()
        if __name__ == "__main__":
            x.train()
        if "__main__" == __name__:
            x.train()
        else:
            x.train()
        """)
    tree = ast.parse(src)
    assert [_guarded(tree, line) for line in range(1, 9)] == [
        False, False, False, True, False, True, False, False]


def test_episode_tracker_follows_interleaved_workers():
    """Batches of two workers in any order give the episode statistics of each
    worker's stream tracked alone (episodes span batches)."""
    def batch(ids, rewards, done):
        B, T = rewards.shape
        flag = torch.zeros(B, T, 1, dtype=torch.bool)
        return TensorDict({
            ("collector", "traj_ids"): ids,
            ("next", "agents", "reward"): rewards.reshape(B, T, 1, 1).expand(B, T, 2, 1),
            ("next", "done"): done.reshape(B, T, 1),
            ("next", "connected"): ~flag, ("next", "collision"): flag,
            ("next", "poi_coverage"): torch.ones(B, T, 3),
        }, batch_size=[B, T])

    g = torch.Generator().manual_seed(0)
    streams = []
    for w in range(2):  # worker w: 2 envs, 3 batches of 4 steps, episodes of 6 steps
        done = torch.zeros(2, 12, dtype=torch.bool)
        done[:, 5::6] = True
        ids = 100 * w + torch.arange(2).unsqueeze(1) * 10 + torch.cumsum(done, 1) - done.long()
        r = torch.rand(2, 12, generator=g)
        streams.append([batch(ids[:, k:k + 4], r[:, k:k + 4], done[:, k:k + 4])
                        for k in range(0, 12, 4)])
    alone = []
    for s in streams:
        tr = EpisodeTracker(1.0)
        alone += [tr.update(b) for b in s]
    tr = EpisodeTracker(1.0)
    mixed = [tr.update(b) for pair in zip(*streams) for b in pair]
    key = lambda o: sorted(o.items())  # noqa: E731
    assert sorted(map(key, mixed)) == sorted(map(key, alone))
    assert sum(o["n"] for o in mixed) == 8 and all(
        o["steps"] == 6 for o in mixed if o["n"])


def test_unguarded_script_fails_instead_of_hanging(tmp_path):
    """An async collector started at a script's top level (no `__main__` guard) used to
    wait forever for its worker; now the run stops at once and says why."""
    script = tmp_path / "train_unguarded.py"
    script.write_text(textwrap.dedent(f"""\
        from safe_coverage.training import Trainer, load_config
        cfg = {{**{TINY!r}, "collector": "async", "logdir": {str(tmp_path / "run")!r}}}
        Trainer(load_config("fast", cfg)).train()
        """))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                          timeout=240, env=env, cwd=tmp_path)
    assert proc.returncode != 0
    assert "CollectorError" in proc.stderr and 'if __name__ == "__main__":' in proc.stderr
    assert "line 3" in proc.stderr


# ---------------------------------------------------------------------- local workers
def test_multi_sync_collects_from_both_workers_with_the_current_weights(tmp_path):
    """Every batch holds both workers' envs (their own layouts) and was collected with
    the weights of the round of updates before it."""
    cfg = tiny(tmp_path, "multi_sync", total_frames=192)
    tr = Trainer(cfg)
    starts, seen = first_layouts(cfg), []

    def check(trainer, batch):
        seen.append(batch.shape)
        assert acts_like(trainer.parts.policy, batch)
        if len(seen) == 1:
            B = cfg.num_envs
            for w, layout in enumerate(starts):
                assert torch.equal(batch["poi_position"][w * B:(w + 1) * B, 0], layout)

    spying(tr, check)
    counters = tr.train()["counters"]
    assert seen == [torch.Size([8, 8])] * 3 and counters["frames"] == 192
    assert counters["updates"] == 6


def resume_then_kill(tmp_path, collector, kill, check=None):
    """A 128-frame sync run, resumed with `collector`: its first batches come from
    every worker (their own layouts, seeded from `seed + iterations`), the counters
    continue, and `kill(trainer)` once every worker has delivered stops the run with a
    `CollectorError` long before its end; `check(trainer, batch)` runs on every batch.
    Returns the trainer and the error's message."""
    Trainer(tiny(tmp_path, "sync", logdir=str(tmp_path / "run"))).train()
    assert load_checkpoint(tmp_path / "run" / "checkpoints" / "last.pt")["counters"]["frames"] == 128
    cfg = tiny(tmp_path, collector, total_frames=64 * 30, logdir=str(tmp_path / "run"))
    tr = Trainer(cfg)
    starts = first_layouts(cfg, iterations=2)
    B, seen, counters = cfg.num_envs, set(), []

    def watch(trainer, batch):
        if check is not None:
            check(trainer, batch)
        counters.append(dict(trainer.counters))
        first = batch["poi_position"][:, 0]
        for w, layout in enumerate(starts):
            if any(torch.equal(first[r:r + B], layout) for r in range(0, len(first), B)):
                seen.add(w)
        if len(seen) == len(starts) and None not in counters:
            kill(trainer)
            counters.append(None)  # killed once

    spying(tr, watch)
    with pytest.raises(CollectorError) as err:
        tr.train(resume=True)
    assert counters[0]["frames"] == 128 + 64 and counters[0]["iterations"] == 3
    assert None in counters and len(counters) < 30, "not stopped by the killed worker"
    return tr, str(err.value)


def test_multi_async_resumes_and_a_killed_worker_stops_the_run(tmp_path):
    def kill(trainer):
        os.kill(trainer._collector.procs[0].pid, signal.SIGKILL)

    tr, msg = resume_then_kill(tmp_path, "multi_async", kill)
    assert "multi_async" in msg and "worker process died" in msg and "--resume" in msg
    assert all(not p.is_alive() for p in tr._collector.procs)


# ---------------------------------------------------------------------- Ray
@needs_ray
def test_ray_trains_resumes_and_a_killed_actor_stops_the_run(tmp_path):
    """A local 2-actor Ray cluster: every batch holds both actors' envs and was
    collected with the trainer's current weights; resume continues the counters; a
    killed actor stops the run with a message."""
    import ray

    def kill(trainer):
        ray.kill(trainer._collector.remote_collectors[0])

    shapes = []

    def check(trainer, batch):
        assert acts_like(trainer.parts.policy, batch)
        shapes.append(batch.shape)

    _, msg = resume_then_kill(tmp_path, "ray", kill, check)
    assert "ray" in msg and "actor died" in msg and "--resume" in msg
    assert shapes and all(shape == torch.Size([8, 8]) for shape in shapes)
    assert ray.nodes()[0]["NodeManagerAddress"] == "127.0.0.1"  # loopback only


def test_a_failed_weight_send_to_ray_actors_stops_the_run_with_a_message():
    """An actor killed between batches closes its end of the gloo group that carries
    the weights: the send raises a RuntimeError, which must stop the run as a
    CollectorError (other RuntimeErrors of in-process collectors pass unchanged)."""
    from safe_coverage.training.distributed import push_weights

    class Remote:
        remote_collectors = [object(), object()]

        def update_policy_weights_(self):
            raise RuntimeError("Connection closed by peer [127.0.0.1]:19622")

    class Local:
        def update_policy_weights_(self):
            raise RuntimeError("a bug")

    with pytest.raises(CollectorError, match=r"collector='ray'.*actor died.*--resume"):
        push_weights(Remote(), "collector='ray'")
    with pytest.raises(RuntimeError, match="a bug"):
        push_weights(Local(), "collector='sync'")
