"""The candidate grammar of the lookahead planner: which rules a list of specs names.

Two steps, both here. `resolve_candidates` turns the names a command line or a Table I
option may use into specs of one scenario (a learned algorithm such as `"cem"`: its
checkpoint shipped for that scenario; a path with `{scenario}` in it: that scenario's
path). `make_candidates` turns specs into the planner's rules (`AssignmentPolicy`
objects): `"default"`, a rule name with its options, or a checkpoint of a learned rule.

A checkpoint is read by the reader that `register_checkpoint_reader` set:
`safe_coverage.training` registers `load_trained`'s when it is imported. This floor sits
below it and does not import it at import time; the first checkpoint candidate imports
it when no reader is registered yet, so a checkpoint works without a prior import.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Mapping, Sequence
from importlib import import_module
from pathlib import Path
from typing import Any

from tensordict.nn import TensorDictModuleBase

from ..checkpoints import CheckpointError, shipped_algos, shipped_checkpoint
from ..envs.config import CoverageConfig
from .assignment import AssignmentPolicy, GreedyAssignmentPolicy, HungarianAssignmentPolicy
from .registry import CONTROLLERS

__all__ = ["DEFAULT", "CandidateSpec", "CheckpointReader", "assignment_rules", "default_candidates",
           "make_candidates", "register_checkpoint_reader", "resolve_candidates"]

DEFAULT = "default"
"""The candidate spec that stands for the nine rules of `default_candidates`."""

CandidateSpec = AssignmentPolicy | str | Path | Mapping[str, Mapping[str, Any]]
"""One item of `make_candidates`' list (see there)."""

CheckpointReader = Callable[[Path], TensorDictModuleBase]
"""How a checkpoint file becomes its trained policy; raises `CheckpointError` when the
file is not a usable checkpoint."""


_READER: list[CheckpointReader] = []


def register_checkpoint_reader(reader: CheckpointReader) -> None:
    """Set how candidate checkpoints are read (the last one registered is used)."""
    _READER[:] = [reader]


def assignment_rules() -> dict[str, type[AssignmentPolicy]]:
    """The registered controllers (`CONTROLLERS`) that are assignment rules, by name: the
    rules a candidate spec can name (`greedy`, `hungarian`, and any registered since)."""
    return {n: c for n, c in sorted(CONTROLLERS.items())
            if isinstance(c, type) and issubclass(c, AssignmentPolicy)}


def default_candidates(config: CoverageConfig) -> list[AssignmentPolicy]:
    """Nine rules: greedy matching with cohesion 0, 5, 10, 20 and the Hungarian assignment
    with cohesion 0, 5, 10, 20, 40."""
    return ([GreedyAssignmentPolicy(config, cohesion=w) for w in (0.0, 5.0, 10.0, 20.0)]
            + [HungarianAssignmentPolicy(config, cohesion=w) for w in (0.0, 5.0, 10.0, 20.0, 40.0)])


def resolve_candidates(specs: Any, scenario: str) -> list[Any]:
    """The candidate specs `specs` for `scenario`: a learned algorithm's name (`"cem"`)
    becomes its checkpoint shipped for `scenario`, and a checkpoint path with
    `{scenario}` in it (`out/ckpt/cem_{scenario}.pt`) that scenario's path; every other
    item is kept as it is, once checked to be a candidate.

    Raises:
        ValueError: `specs` is not a list, a learned algorithm without a checkpoint
            shipped for `scenario`, or an item that is not a candidate.
    """
    if not isinstance(specs, (list, tuple)):
        raise ValueError(f"candidates: a list such as [cem, {{hungarian: {{cohesion: 0}}}}], "
                         f"got {specs!r}")
    resolved = []
    for spec in specs:
        if isinstance(spec, str) and spec in shipped_algos():
            path = shipped_checkpoint(spec, scenario)
            if path is None:
                raise ValueError(f"candidates: no {spec} checkpoint is shipped for ({scenario}); "
                                 "give a checkpoint path instead")
            spec = path
        elif isinstance(spec, str) and spec.endswith(".pt"):
            spec = spec.replace("{scenario}", scenario)
        elif isinstance(spec, str) and spec not in (DEFAULT, *assignment_rules()):
            raise ValueError(f"candidates: {spec!r} is not a candidate; accepted: {DEFAULT!r}, a rule "
                             f"name {list(assignment_rules())} or {{RULE: {{OPTION: VALUE}}}}, a learned "
                             "algorithm whose policy is an assignment rule (its shipped checkpoint: "
                             "cem), or a checkpoint path ending in .pt")
        resolved.append(spec)
    return resolved


def _is_checkpoint(spec: Any) -> bool:
    return isinstance(spec, Path) or (isinstance(spec, str) and spec.endswith(".pt"))


def make_candidates(specs: Sequence[CandidateSpec], config: CoverageConfig) -> list[AssignmentPolicy]:
    """The planner's rules from a list of specs, each item one of:

    - an `AssignmentPolicy`, used as it is;
    - `"default"` (`DEFAULT`): the nine rules of `default_candidates`;
    - `"greedy"` or `"hungarian"`: that rule at its default weights, or a one-key mapping
      such as `{"hungarian": {"cohesion": 0}}`: that rule with these keyword arguments;
    - a checkpoint (a `Path`, or a `str` ending in `.pt`): its trained policy, which must
      be an assignment rule (the `cem` algorithm's learned cost); it runs with `config`,
      like the hand-made candidates.

    Raises:
        ValueError: an empty list, an unknown rule name or option, a missing checkpoint,
            or a checkpoint whose policy is not an assignment rule; each message names
            the item and what is accepted.
    """
    rules = assignment_rules()
    accepted = (f"accepted: an AssignmentPolicy, {DEFAULT!r}, a rule name {list(rules)}, "
                "{RULE: {OPTION: VALUE}}, or a checkpoint path ending in .pt")
    if isinstance(specs, (str, Path, Mapping)) or not isinstance(specs, Sequence):
        raise ValueError(f"candidates: a list of candidate specs such as "
                         f"['default'] or [{{'hungarian': {{'cohesion': 0}}}}, 'cem_a.pt'], "
                         f"got {specs!r}")
    out: list[AssignmentPolicy] = []
    for spec in specs:
        if isinstance(spec, AssignmentPolicy):
            out.append(spec)
        elif spec == DEFAULT:
            out.extend(default_candidates(config))
        elif isinstance(spec, str) and spec in rules:
            out.append(rules[spec](config))
        elif isinstance(spec, Mapping) and len(spec) == 1 and next(iter(spec)) in rules:
            (name, options), = spec.items()
            if not isinstance(options, Mapping):
                raise ValueError(f"candidates: {spec!r}: the options of {name!r} must be a "
                                 "mapping of keyword arguments")
            known = [k for k in inspect.signature(rules[name].__init__).parameters
                     if k not in ("self", "config", "action_key")]
            unknown = sorted(set(options) - set(known))
            if unknown:
                raise ValueError(f"candidates: {spec!r}: unknown option(s) {unknown} of {name!r}; "
                                 f"accepted: {known}")
            try:
                out.append(rules[name](config, **options))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"candidates: {spec!r}: {exc}") from None
        elif _is_checkpoint(spec):
            out.append(_learned_rule(Path(spec), config))
        else:
            raise ValueError(f"candidates: {spec!r} is not a candidate spec; {accepted}")
    if not out:
        raise ValueError("candidates: give at least one assignment rule")
    return out


def _learned_rule(path: Path, config: CoverageConfig) -> AssignmentPolicy:
    """The trained assignment rule in checkpoint `path` (read by the registered
    `CheckpointReader`), bound to `config`."""
    if not path.is_file():
        raise ValueError(f"candidates: checkpoint {path} does not exist")
    if not _READER:
        import_module("safe_coverage.training")  # registers `load_trained`'s reader
    try:
        policy = _READER[0](path)
    except CheckpointError as exc:
        raise ValueError(f"candidates: {exc}") from None
    if not isinstance(policy, AssignmentPolicy):
        raise ValueError(f"candidates: checkpoint {path} holds a {type(policy).__name__}, not an "
                         "assignment rule (train one with --algo cem)")
    policy.config = config
    return policy
