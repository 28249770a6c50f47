"""Checkpoint files and the trainer's save / load, without training runs.

`training/checkpoint.py` (atomic writes, clear errors, RNG states, slim copies, the
commit of the running code) and `Trainer.state` / `save` / `load` /
`_restore_streams`, each judged on what it restores or writes: the next random draws,
the stored tensors, the file's mode and the messages' named fields. The end-to-end
resume (a killed and resumed run continues bit for bit) is
`tests/test_training.py::test_resume_mid_episode_continues_bit_for_bit`.
"""

from __future__ import annotations

import functools
import io
import os
import random
import re
import shutil
import stat
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from safe_coverage import __version__
from safe_coverage.training import CheckpointError, Trainer, load_checkpoint, load_config
from safe_coverage.training import checkpoint as ck

TINY = {
    "num_envs": 3, "frames_per_batch": 30, "total_frames": 60, "init_random_frames": 30,
    "batch_size": 8, "updates_per_batch": 1, "hidden": 16, "buffer_size": 256,
    "progress_bar": False, "env_overrides": {"max_steps": 20}, "collector": "sync",
}


def tiny(tmp_path, algo="maddpg", **kw):
    return load_config("fast", {**TINY, "algo": algo, "logdir": str(tmp_path / "run"), **kw})


def flat(tree):
    """Every tensor / number of a nested state dict, in a fixed order."""
    if isinstance(tree, dict):
        return [x for k in sorted(tree, key=str) for x in flat(tree[k])]
    if isinstance(tree, (list, tuple)):
        return [x for v in tree for x in flat(v)]
    return [tree]


def same(a, b) -> bool:
    fa, fb = flat(a), flat(b)
    return len(fa) == len(fb) and all(
        torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y for x, y in zip(fa, fb))


def draws():
    """One draw from each global stream (numpy's Gaussian uses its cached half)."""
    return (torch.rand(3).tolist(), np.random.standard_normal(), np.random.randint(1 << 30),
            random.random())


# ---------------------------------------------------------------- checkpoint.py
def test_rng_state_round_trip_restores_every_stream():
    torch.manual_seed(3)
    np.random.seed(4)
    random.seed(5)
    np.random.standard_normal()  # leaves numpy a cached Gaussian: has_gauss = 1
    saved = ck.rng_state()
    assert saved["numpy"][3] == 1 and isinstance(saved["numpy"][4], float)
    first = draws()
    assert draws() != first
    ck.set_rng_state(saved)
    assert draws() == first
    # the stored state survives a weights_only round trip through a file
    ck.set_rng_state(saved)
    expected = draws()
    buf = io.BytesIO()
    torch.save(saved, buf)
    buf.seek(0)
    ck.set_rng_state(torch.load(buf, weights_only=True))
    assert draws() == expected


def test_rng_state_numpy_fields_are_exact():
    np.random.seed(11)
    np.random.standard_normal()
    name, keys, pos, has_gauss, cached = np.random.get_state()
    got = ck.rng_state()["numpy"]
    assert got[0] == name == "MT19937"
    assert got[1].dtype == torch.int64 and np.array_equal(got[1].numpy(), keys.astype(np.int64))
    assert (got[2], got[3], got[4]) == (pos, has_gauss, cached)


def test_save_checkpoint_is_atomic_shared_and_tagged(tmp_path):
    path = tmp_path / "a" / "b" / "c.pt"
    out = ck.save_checkpoint(path, {"x": torch.arange(3), "config": {"algo": "iql"}})
    assert out == path and path.is_file()
    assert stat.S_IMODE(path.stat().st_mode) == 0o644
    assert os.listdir(path.parent) == ["c.pt"], "no temporary file is left behind"
    data = load_checkpoint(path)
    assert data["format"] == ck.FORMAT == "safe-coverage-checkpoint"
    assert data["version"] == ck.VERSION == 1
    assert torch.equal(data["x"], torch.arange(3)) and data["config"] == {"algo": "iql"}
    # a payload that cannot be written leaves the old file and no temporary behind
    with pytest.raises(Exception):  # noqa: B017 - torch's pickling error type varies
        ck.save_checkpoint(path, {"bad": lambda: 0})
    assert os.listdir(path.parent) == ["c.pt"]
    assert torch.equal(load_checkpoint(path)["x"], torch.arange(3))


def test_save_checkpoint_writes_a_named_temporary_beside_the_target(tmp_path, monkeypatch):
    """The temporary is in the target's folder (the rename is atomic only within one
    file system) and named `<name>.<random>.tmp`, so a crash leaves a recognisable file."""
    written = []
    real = torch.save

    def spy(obj, f, *args, **kwargs):
        written.append(Path(f))
        return real(obj, f, *args, **kwargs)

    monkeypatch.setattr(torch, "save", spy)
    path = ck.save_checkpoint(tmp_path / "ck" / "last.pt", {"x": 1})
    (tmp,) = written
    assert tmp.parent == path.parent
    assert re.fullmatch(r"last\.pt\..+\.tmp", tmp.name), tmp.name
    assert not tmp.exists() and load_checkpoint(path)["x"] == 1


def test_load_checkpoint_errors_name_the_problem(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "dir.pt").mkdir()
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "dir.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt or unreadable"):
        load_checkpoint(bad)
    for i, payload in enumerate(([1, 2], {"format": "other"}, {"version": 1})):
        p = tmp_path / f"foreign{i}.pt"
        torch.save(payload, p)
        with pytest.raises(CheckpointError, match="is not a safe-coverage checkpoint"):
            load_checkpoint(p)
    old = tmp_path / "old.pt"
    torch.save({"format": ck.FORMAT, "version": 0}, old)
    with pytest.raises(CheckpointError, match=r"checkpoint version 0 != 1"):
        load_checkpoint(old)
    path = ck.save_checkpoint(tmp_path / "ok.pt", {"config": {"algo": "iql", "num_envs": 4}})
    assert load_checkpoint(path, expect={"algo": "iql", "num_envs": 4})["config"]["algo"] == "iql"
    with pytest.raises(CheckpointError, match=r"made with num_envs=4, but this run has num_envs=8"):
        load_checkpoint(path, expect={"algo": "iql", "num_envs": 8})
    with pytest.raises(CheckpointError, match=r"made with hidden=None, but this run has hidden=32"):
        load_checkpoint(path, expect={"hidden": 32})
    bare = ck.save_checkpoint(tmp_path / "bare.pt", {})
    with pytest.raises(CheckpointError, match=r"made with algo=None, but this run has algo='iql'"):
        load_checkpoint(bare, expect={"algo": "iql"})


def test_load_checkpoint_maps_to_cpu(tmp_path, monkeypatch):
    seen = {}
    real = torch.load

    def spy(*args, **kwargs):
        seen.update(kwargs)
        return real(*args, **kwargs)

    path = ck.save_checkpoint(tmp_path / "x.pt", {})
    monkeypatch.setattr(torch, "load", spy)
    load_checkpoint(path)
    assert seen == {"map_location": "cpu", "weights_only": True}


def test_slim_checkpoint_keeps_the_deployable_part(tmp_path):
    full = {"config": {"algo": "iql"}, "env_config": {"n": 3}, "algo": "iql",
            "policy": {"w": torch.ones(2)}, "counters": {"frames": 5}, "git_commit": "abc",
            "loss": {"w": torch.zeros(100)}, "optimizers": {}, "rng": {}}
    src = ck.save_checkpoint(tmp_path / "full.pt", full)
    dst = ck.slim_checkpoint(src, tmp_path / "ship" / "slim.pt", command="cmd", seed=7)
    assert dst == tmp_path / "ship" / "slim.pt"
    data = load_checkpoint(dst)
    assert set(data) == {"format", "version", "config", "env_config", "algo", "policy",
                         "counters", "git_commit", "provenance"}
    assert data["provenance"] == {"command": "cmd", "seed": 7}
    assert torch.equal(data["policy"]["w"], torch.ones(2)) and data["git_commit"] == "abc"
    partial = ck.save_checkpoint(tmp_path / "partial.pt", {"policy": {}, "config": {}})
    assert set(load_checkpoint(ck.slim_checkpoint(partial, tmp_path / "p2.pt"))) == {
        "format", "version", "policy", "config", "provenance"}


@pytest.fixture
def git_repo(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    root = tmp_path / "checkout"
    (root / "safe_coverage").mkdir(parents=True)
    (root / "pyproject.toml").write_text('[project]\nname = "safe-coverage"\n')
    env = dict(os.environ, GIT_AUTHOR_NAME="t", GIT_AUTHOR_EMAIL="t@t", GIT_COMMITTER_NAME="t",
               GIT_COMMITTER_EMAIL="t@t")
    for cmd in (["init", "-q"], ["add", "."], ["commit", "-q", "-m", "x"]):
        subprocess.run(["git", *cmd], cwd=root, check=True, env=env, capture_output=True)
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, check=True,
                          capture_output=True, text=True).stdout.strip()
    return root, head


def test_project_commit_only_for_the_projects_own_checkout(git_repo, tmp_path):
    root, head = git_repo
    assert len(head) == 40
    assert ck.project_commit(root / "safe_coverage") == head
    assert ck.project_commit(str(root / "safe_coverage")) == head
    # a package folder deeper inside the work tree: its parent is not the top
    (root / "vendor" / "safe_coverage").mkdir(parents=True)
    (root / "vendor" / "pyproject.toml").write_text('name = "safe-coverage"\n')
    assert ck.project_commit(root / "vendor" / "safe_coverage") is None
    # another project's pyproject at the top of a work tree
    (root / "pyproject.toml").write_text('[project]\nname = "other"\n')
    assert ck.project_commit(root / "safe_coverage") is None
    # no pyproject, and no git work tree
    (root / "pyproject.toml").unlink()
    assert ck.project_commit(root / "safe_coverage") is None
    plain = tmp_path / "plain"
    (plain / "safe_coverage").mkdir(parents=True)
    (plain / "pyproject.toml").write_text('name = "safe-coverage"\n')
    assert ck.project_commit(plain / "safe_coverage") is None


def test_git_helper_returns_none_on_failure(git_repo, tmp_path, monkeypatch):
    root, head = git_repo
    assert ck._git(root, "rev-parse", "HEAD") == head
    assert ck._git(root, "no-such-subcommand") is None
    assert ck._git(tmp_path / "does-not-exist", "status") is None  # OSError: no such cwd
    calls = {}

    def slow(*args, **kwargs):
        calls.update(kwargs)
        raise subprocess.TimeoutExpired(args[0], kwargs.get("timeout"))

    monkeypatch.setattr(subprocess, "run", slow)
    assert ck._git(root, "status") is None
    assert calls == {"capture_output": True, "text": True, "cwd": root, "timeout": 5}


def test_git_commit_of_a_checkout_or_the_installed_version(monkeypatch):
    seen = []
    monkeypatch.setattr(ck, "project_commit", lambda d: seen.append(d) or "f" * 40)
    assert ck.git_commit() == "f" * 40
    assert seen[0] == ck.Path(ck.__file__).resolve().parents[1]
    monkeypatch.setattr(ck, "project_commit", lambda d: None)
    assert ck.git_commit() == f"unknown (safe-coverage {__version__})"


# ---------------------------------------------------------------- Trainer save / load
def step_optimizers(tr: Trainer, seed: int) -> None:
    """Give every optimiser a state (moments, step count) without a training run."""
    g = torch.Generator().manual_seed(seed)
    for opt in tr.parts.optimizers.values():
        for group in opt.param_groups:
            for p in group["params"]:
                p.grad = torch.randn(p.shape, generator=g)
        opt.step()


def test_state_holds_every_part_as_copies(tmp_path):
    tr = Trainer(tiny(tmp_path))
    tr.counters["frames"] = 7
    s = tr.state()
    assert set(s) == {"config", "env_config", "algo", "policy", "loss", "exploration",
                      "optimizers", "counters", "rng", "env_generator", "rollout", "git_commit"}
    assert s["config"] == tr.cfg.to_dict() and s["env_config"] == tr.env_config.to_dict()
    assert s["algo"] == "maddpg" and s["rollout"] is None and s["git_commit"] == ck.git_commit()
    assert same(s["policy"], tr.parts.policy.state_dict())
    assert same(s["loss"], tr.parts.loss.state_dict())
    assert same(s["exploration"], tr.parts.exploration_module.state_dict())
    assert set(s["optimizers"]) == set(tr.parts.optimizers) == {"actor", "critic"}
    assert torch.equal(s["env_generator"], Trainer._base(tr.env)._generator.get_state())
    assert torch.equal(s["rng"]["torch"], torch.get_rng_state())
    tr.counters["frames"] = 9
    assert s["counters"]["frames"] == 7, "the counters are a copy"


def test_rollout_state_holds_env_state_and_carrier_copies(tmp_path):
    tr = Trainer(tiny(tmp_path))
    base = Trainer._base(tr.env)
    base.reset()
    carrier = TensorDict({"agents": TensorDict({"observation": torch.randn(3, 4, 2)}, [3, 4]),
                          "done": torch.zeros(3, 1, dtype=torch.bool)}, [3])
    tr._carrier = carrier
    r = tr._rollout_state()
    assert set(r) == {"env_state", "carrier"}
    assert same(r["env_state"], base.get_state().to_dict())
    assert set(r["carrier"]) == {"agents/observation", "done"}
    assert torch.equal(r["carrier"]["agents/observation"], carrier["agents", "observation"])
    carrier["agents", "observation"].zero_()
    assert r["carrier"]["agents/observation"].abs().sum() > 0, "the carrier is a copy"


def test_save_writes_the_checkpoint_and_the_buffer_when_asked(tmp_path):
    tr = Trainer(tiny(tmp_path))
    path = tr.save()
    assert path == tmp_path / "run" / "checkpoints" / "last.pt" and path.is_file()
    assert not (path.parent / "replay_buffer").exists()
    assert tr.save("other.pt") == path.parent / "other.pt"
    assert load_checkpoint(path)["algo"] == "maddpg"
    tr2 = Trainer(tiny(tmp_path / "b", save_replay_buffer=True))
    tr2.buffer.extend(TensorDict({"x": torch.randn(4, 2)}, [4]))
    p2 = tr2.save()
    assert (p2.parent / load_checkpoint(p2)["replay_buffer"]).is_dir()


def test_a_save_killed_while_writing_the_buffer_leaves_the_last_checkpoint_whole(tmp_path):
    """The buffer is written before the checkpoint that names it: killed in the middle
    of the next save, the run still resumes from the previous checkpoint with the
    buffer of that checkpoint's step; a completed save removes the older buffer."""
    tr = Trainer(tiny(tmp_path, save_replay_buffer=True))
    tr.buffer.extend(TensorDict({"x": torch.arange(4.0)[:, None]}, [4]))
    tr.counters["frames"] = 4
    path = tr.save()
    tr.buffer.extend(TensorDict({"x": torch.arange(4.0, 9.0)[:, None]}, [5]))
    tr.counters["frames"] = 9
    real = type(tr.buffer).dumps

    def killed(buffer, where):
        real(buffer, where)
        raise KeyboardInterrupt  # the process dies before the checkpoint is written

    tr.buffer.dumps = functools.partial(killed, tr.buffer)
    with pytest.raises(KeyboardInterrupt):
        tr.save()
    back = Trainer(tiny(tmp_path, save_replay_buffer=True))
    back.load(path)
    assert back.counters["frames"] == 4 and len(back.buffer) == 4
    assert torch.equal(back.buffer[:]["x"], torch.arange(4.0)[:, None])
    tr.buffer.dumps = functools.partial(real, tr.buffer)
    tr.save()
    assert [p.name for p in path.parent.glob("replay_buffer*")] == ["replay_buffer_000000000009"]
    again = Trainer(tiny(tmp_path, save_replay_buffer=True))
    again.load(path)
    assert again.counters["frames"] == 9 and len(again.buffer) == 9


def test_load_restores_weights_optimisers_streams_and_buffer(tmp_path):
    src = Trainer(tiny(tmp_path, save_replay_buffer=True))
    step_optimizers(src, 0)
    src.counters.update(frames=30, updates=2, iterations=1, episodes=4)
    td = Trainer._base(src.env).reset()
    src.buffer.extend(TensorDict({"x": torch.randn(5, 2)}, [5]))
    gen = Trainer._base(src.env)._generator
    torch.rand(3, generator=gen)  # move the env generator on
    np.random.standard_normal()
    path = src.save()
    after_save = draws()
    env_draw = torch.rand(4, generator=gen)
    del td

    dst = Trainer(tiny(tmp_path, save_replay_buffer=True, seed=1))
    assert not same(dst.parts.policy.state_dict(), src.parts.policy.state_dict())
    dst.load(path)
    assert draws() == after_save, "torch, numpy and python streams restored"
    assert torch.equal(torch.rand(4, generator=Trainer._base(dst.env)._generator), env_draw)
    assert dst.counters == src.counters and dst.counters is not src.counters
    assert same(dst.parts.policy.state_dict(), src.parts.policy.state_dict())
    assert same(dst.parts.loss.state_dict(), src.parts.loss.state_dict())
    assert same(dst.parts.exploration_module.state_dict(),
                src.parts.exploration_module.state_dict())
    for name, opt in src.parts.optimizers.items():
        assert opt.state_dict()["state"], name
        assert same(dst.parts.optimizers[name].state_dict(), opt.state_dict()), name
    assert len(dst.buffer) == 5 and torch.equal(dst.buffer[:]["x"], src.buffer[:]["x"])
    assert dst._resumed is not None and dst._resumed["counters"] == src.counters

    # without save_replay_buffer the stored buffer is left alone
    plain = Trainer(tiny(tmp_path, seed=2))
    plain.load(path)
    assert len(plain.buffer) == 0


@pytest.mark.parametrize("field,value", [("algo", "iql"), ("scenario", "b"), ("hidden", 8),
                                         ("depth", 3), ("share_params", False), ("num_envs", 2)])
def test_load_refuses_another_run_configuration(tmp_path, field, value):
    path = Trainer(tiny(tmp_path)).save()
    other = Trainer(tiny(tmp_path / "o", **{field: value}))
    with pytest.raises(CheckpointError, match=f"made with {field}="):
        other.load(path)


@pytest.mark.parametrize("part", ["policy", "loss", "exploration", "optimizers"])
def test_load_of_a_checkpoint_missing_a_part_fails_clearly(tmp_path, part):
    tr = Trainer(tiny(tmp_path))
    state = tr.state()
    if part == "optimizers":
        state["optimizers"] = {"actor": state["optimizers"]["actor"]}
    else:
        state[part] = {"nope": torch.zeros(1)}
    path = ck.save_checkpoint(tmp_path / "broken.pt", state)
    with pytest.raises(CheckpointError, match="does not fit this model"):
        Trainer(tiny(tmp_path)).load(path)


class _Collector:
    def __init__(self, carrier):
        self._carrier = carrier


def test_restore_streams_puts_back_env_state_and_carrier(tmp_path):
    src = Trainer(tiny(tmp_path))
    base = Trainer._base(src.env)
    base.reset()
    src._carrier = TensorDict(
        {"agents": TensorDict({"observation": torch.randn(3, 4, 2)}, [3, 4]),
         "done": torch.ones(3, 1, dtype=torch.bool)}, [3])
    path = src.save()
    want_env = base.get_state()
    after_save = draws()

    dst = Trainer(tiny(tmp_path, seed=4))
    dst.load(path)
    assert draws() == after_save
    assert dst._resumed is not None, "kept for the collector"
    dst_base = Trainer._base(dst.env)
    dst_base.reset()  # what a collector's construction does
    torch.rand(2)
    carrier = TensorDict({"agents": TensorDict({"observation": torch.zeros(3, 4, 2)}, [3, 4]),
                          "done": torch.zeros(3, 1, dtype=torch.bool)}, [3])
    dst._restore_streams(_Collector(carrier))
    assert dst._resumed is None
    assert draws() == after_save, "the streams are put back again"
    assert same(dst_base.get_state().to_dict(), want_env.to_dict())
    assert torch.equal(carrier["agents", "observation"], src._carrier["agents", "observation"])
    assert carrier["done"].all()
    carrier["agents", "observation"].add_(1)
    assert not torch.equal(carrier["agents", "observation"],
                           load_checkpoint(path)["rollout"]["carrier"]["agents/observation"])
    dst._restore_streams(_Collector(carrier))  # nothing left to restore: a no-op
    assert draws() != after_save


def test_restore_streams_without_rollout_only_restores_streams(tmp_path):
    path = Trainer(tiny(tmp_path)).save()
    after_save = draws()
    dst = Trainer(tiny(tmp_path, seed=4))
    dst.load(path)
    carrier = TensorDict({"done": torch.zeros(3, 1, dtype=torch.bool)}, [3])
    torch.rand(1)
    dst._restore_streams(_Collector(carrier))
    assert dst._resumed is None and not carrier["done"].any()
    assert draws() == after_save
