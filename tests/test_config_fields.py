"""Nothing accepted silently in the training config: each algorithm declares the
`TrainConfig` fields it reads (`Algorithm.config_fields`), the trainer's are
`RUN_FIELDS`, and `load_config` refuses a field set for a run that does not read it.

The declarations are checked against the code: an ast walk from the methods the trainer
calls (`build`, `update`, ...) through `self.`/`cls.`/`super()` calls and the package's
helpers that are handed the config collects every `cfg.NAME` read."""

from __future__ import annotations

import ast
import dataclasses
import inspect
import json
import textwrap
import warnings
from importlib import resources
from pathlib import Path

import pytest
import yaml

import safe_coverage.training.distributed as distributed
import safe_coverage.training.trainer as trainer
from safe_coverage.algorithms import ALGORITHMS, Algorithm
from safe_coverage.algorithms.base import SHIELD_CONFIG_FIELDS
from safe_coverage.cli import main
from safe_coverage.training import TrainConfig, TrainConfigError, load_config
from safe_coverage.training.config import (
    RUN_FIELDS,
    SHARED_PRESETS,
    fields_read,
    preset_algo,
    preset_names,
)

FIELDS = {f.name for f in dataclasses.fields(TrainConfig)}
CHECKPOINTS = Path(__file__).resolve().parents[1] / "safe_coverage" / "checkpoints"
#: the methods of an algorithm that the trainer, loading and evaluation call
ENTRIES = ["__init__", *(n for n, v in vars(Algorithm).items() if not n.startswith("_")
                         and (isinstance(v, classmethod) or inspect.isfunction(v)))]


def _func(obj):
    obj = getattr(obj, "__func__", obj)
    return obj if inspect.isfunction(obj) else None


def _is_cfg(node) -> bool:
    """`cfg` or `self.cfg`."""
    return (isinstance(node, ast.Name) and node.id == "cfg") or (
        isinstance(node, ast.Attribute) and node.attr == "cfg"
        and isinstance(node.value, ast.Name) and node.value.id == "self")


def _reads_in(tree: ast.AST) -> set[str]:
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and _is_cfg(node.value):
            if node.attr in FIELDS:
                out.add(node.attr)
            elif node.attr == "shield_spec":  # TrainConfig.shield_spec() reads the shield's
                out |= SHIELD_CONFIG_FIELDS
    return out


def code_reads(cls: type[Algorithm]) -> set[str]:
    """The `TrainConfig` fields that `cls`'s code reads (see the module docstring), with
    the trainer's reads on its behalf: the shield's fields for an algorithm that can act
    through the shield (`make_env`), `init_random_frames` for an off-policy one (the
    collector's warm-up)."""
    seen, out = set(), set()

    def owner_of(name):
        return next((k for k in cls.__mro__ if name in vars(k)), None)

    def walk(fn, owner):
        if fn is None or fn in seen or not fn.__module__.startswith("safe_coverage"):
            return
        seen.add(fn)
        tree = ast.parse(textwrap.dedent(inspect.getsource(fn)))
        out.update(_reads_in(tree))
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) \
                    and f.value.id in ("self", "cls"):
                k = owner_of(f.attr)
                if k is not None:
                    walk(_func(vars(k)[f.attr]), k)
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Call) \
                    and isinstance(f.value.func, ast.Name) and f.value.func.id == "super":
                mro = cls.__mro__ if owner in cls.__mro__ else owner.__mro__
                k = next((k for k in mro[mro.index(owner) + 1:] if f.attr in vars(k)), None)
                if k is not None:
                    walk(_func(vars(k)[f.attr]), k)
            elif isinstance(f, ast.Name) and any(_is_cfg(a) for a in node.args):
                target = fn.__globals__.get(f.id)  # a helper handed the config
                if inspect.isclass(target):
                    walk(_func(vars(target).get("__init__")), target)
                else:
                    walk(_func(target), None)

    for name in ENTRIES:
        k = owner_of(name)
        if k is not None:
            walk(_func(vars(k)[name]), k)
    if cls.uses_shield or _func(cls.shielded) is not _func(Algorithm.shielded):
        out |= SHIELD_CONFIG_FIELDS
    if not cls.on_policy():
        out.add("init_random_frames")
    return out


def _quiet_load(preset, overrides=None):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return load_config(preset, overrides)


# ------------------------------------------------------------------ the declarations
def test_the_walk_sees_the_entry_points():
    assert {"__init__", "build", "validate_config", "update", "process_batch",
            "make_buffer", "ready", "store", "shielded"} <= set(ENTRIES)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_declared_fields_are_the_fields_the_code_reads(name):
    cls = ALGORITHMS[name]
    reads = code_reads(cls) - RUN_FIELDS
    assert cls.config_fields == reads, (
        f"{cls.__qualname__}.config_fields: declared but not read "
        f"{sorted(cls.config_fields - reads)}, read but not declared {sorted(reads - cls.config_fields)}")
    assert not cls.config_fields & RUN_FIELDS
    if cls.shield_switch is not None:
        assert cls.shield_switch in cls.config_fields


def test_run_fields_are_what_the_trainer_reads_for_every_run():
    reads = set()
    for module in (trainer, distributed):
        reads |= _reads_in(ast.parse(inspect.getsource(module)))
    # read on the algorithm's behalf only: the shield when it acts through it, the
    # random warm-up when it is off-policy (both in the algorithms' declarations)
    assert reads - SHIELD_CONFIG_FIELDS - {"init_random_frames"} == RUN_FIELDS


def test_every_field_is_read_by_some_run():
    algorithm_fields = set().union(*(c.config_fields for c in ALGORITHMS.values()))
    assert FIELDS == RUN_FIELDS | algorithm_fields, sorted(FIELDS - RUN_FIELDS - algorithm_fields)


def test_the_shield_switch_drops_the_shield_fields():
    assert not fields_read(TrainConfig(algo="iql")) & SHIELD_CONFIG_FIELDS
    assert SHIELD_CONFIG_FIELDS <= fields_read(TrainConfig(algo="iql", iql_shield=True))
    assert SHIELD_CONFIG_FIELDS <= fields_read(TrainConfig(algo="mappo"))
    assert not fields_read(TrainConfig(algo="maddpg")) & SHIELD_CONFIG_FIELDS


# ------------------------------------------------------------------ load_config
def test_a_field_the_algorithm_does_not_read_is_refused():
    with pytest.raises(TrainConfigError) as err:
        load_config("cem", {"algo": "cem", "lr_actor": 1e-3})
    msg = str(err.value)
    assert "TrainConfig.lr_actor" in msg and "--algo cem" in msg and "\n" not in msg
    assert "read by: dagger, ippo, maddpg, mappo, marlsp, selector" in msg
    with pytest.raises(TrainConfigError, match="shield_options.*not read by --algo maddpg"):
        load_config("fast", {"algo": "maddpg", "shield_options": {"eta": 0.2}})
    with pytest.raises(TrainConfigError, match="iql_shield=false"):
        load_config("fast", {"algo": "iql", "shield_backend": "daqp"})
    with pytest.warns(UserWarning, match="lr_actor") as caught:  # the preset's, not ours
        load_config("fast", {"algo": "iql", "iql_shield": True, "shield_backend": "daqp"})
    assert "shield_backend" not in str(caught[0].message)
    with pytest.raises(TrainConfigError, match="TrainConfig.selector_margin.*read by: selector"):
        load_config("dagger", {"selector_margin": 1.0})


def test_a_preset_for_another_algorithm_is_refused():
    with pytest.raises(TrainConfigError) as err:
        load_config("cem", {"algo": "marlsp"})
    msg = str(err.value)
    assert msg == ("preset 'cem' is made for --algo cem, not --algo marlsp; presets for "
                   "marlsp: fast, paper")
    with pytest.raises(TrainConfigError, match="presets for mappo: ppo"):
        load_config("dagger", {"algo": "mappo"})


@pytest.mark.parametrize("preset,algo", [(p, a) for p, algos in SHARED_PRESETS.items()
                                         for a in algos])
def test_a_shared_preset_warns_once_naming_the_unread_fields(preset, algo):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cfg = load_config(preset, {"algo": algo})
    assert cfg.algo == algo
    unread = sorted(set(yaml_keys(preset)) - fields_read(cfg))
    if not unread:
        assert not caught
        return
    assert len(caught) == 1
    msg = str(caught[0].message)
    assert msg.startswith(f"preset {preset!r}: --algo {algo} does not read ")
    assert all(name in msg for name in unread) and "\n" not in msg


def test_maddpg_and_iql_train_on_the_fast_preset():
    with pytest.warns(UserWarning, match="shield_backend, shield_options"):
        cfg = load_config("fast", {"algo": "maddpg"})
    assert cfg.algo == "maddpg" and cfg.hidden == 256
    with pytest.warns(UserWarning, match="lr_actor"):
        load_config("fast", {"algo": "iql"})


def yaml_keys(preset: str) -> list[str]:
    """The keys a shipped preset sets."""
    root = resources.files("safe_coverage.training") / "presets"
    return list(yaml.safe_load((root / f"{preset}.yaml").read_text()))


@pytest.mark.parametrize("preset", preset_names())
def test_every_preset_loads_with_its_own_algorithm_and_sets_only_read_fields(preset):
    cfg = _quiet_load(preset)  # no warning: every field it sets is read
    assert cfg.algo == preset_algo(preset)
    assert set(yaml_keys(preset)) <= fields_read(cfg)


def test_a_user_yaml_file_sets_only_read_fields(tmp_path):
    path = tmp_path / "mine.yaml"
    path.write_text("algo: cem\nframes_per_batch: 2560\ncem_population: 16\nlr_critic: 0.01\n")
    with pytest.raises(TrainConfigError, match=r"TrainConfig.lr_critic: not read by --algo cem.*"
                                               r"set in .*mine.yaml"):
        load_config(str(path))
    path.write_text("algo: cem\nframes_per_batch: 2560\ncem_population: 16\n")
    assert _quiet_load(str(path)).cem_population == 16


def test_the_command_line_refuses_in_one_line(capsys, tmp_path):
    for argv, words in (
        (["--algo", "cem", "--preset", "cem", "--set", "lr_actor=1e-3"],
         ["TrainConfig.lr_actor", "--algo cem", "read by:"]),
        (["--algo", "marlsp", "--preset", "cem"], ["preset 'cem'", "presets for marlsp"]),
    ):
        code = main(["train", *argv, "--logdir", str(tmp_path / "run")])
        err = capsys.readouterr().err.strip()
        assert code == 2 and len(err.splitlines()) == 1, err
        assert all(w in err for w in words), err
        assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ checkpoints
@pytest.mark.parametrize("path", sorted(CHECKPOINTS.glob("*.pt")), ids=lambda p: p.stem)
def test_every_shipped_checkpoint_loads(path):
    """A stored config records what ran (a shared preset's unread fields included): loading
    it does not check which fields the algorithm reads."""
    from safe_coverage.training.checkpoint import load_checkpoint
    from safe_coverage.training.loading import load_trained

    stored = load_checkpoint(path)["config"]
    trained = load_trained(path)
    assert trained.config.algo == stored["algo"] == json.loads(
        path.with_suffix(".json").read_text()).get("algo", stored["algo"])
