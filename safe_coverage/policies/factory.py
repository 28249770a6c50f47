"""Controllers by name for a scenario: `NAME` as registered, `NAME+shield` behind the
controller shield, with keyword options whose candidate names are resolved for the
scenario. The command line, Table I and the benchmarks build their controllers here.
"""

from __future__ import annotations

from typing import Any

from tensordict.nn import TensorDictModuleBase

from ..shield.backends import available_backends
from .candidates import resolve_candidates
from .registry import controller_names, make_controller

__all__ = ["SHIELD_SUFFIX", "controller_for", "controller_for_name", "controller_options_for",
           "controller_shield", "controller_variants"]

SHIELD_SUFFIX = "+shield"
"""`NAME+shield` runs the controller `NAME` behind `controller_shield`."""


def controller_shield() -> dict[str, Any]:
    """The shield of the `NAME+shield` controller rows: the shipped learners' training
    shield (joint QP, spanning-tree connectivity edges), on the `native` backend where
    a C compiler is available, else `torch` (every backend gives the same certified
    actions to the solver's tolerance)."""
    backend = "native" if "native" in available_backends() else "torch"
    return {"mode": "joint", "backend": backend, "connectivity_edges": "mst"}


def controller_options_for(name: str, scenario: str, options: dict[str, Any]) -> dict[str, Any]:
    """Controller `name`'s keyword `options` for `scenario`: the lookahead planner's
    `candidates` may name a learned algorithm (`"cem"`: its shipped checkpoint for
    `scenario`) and checkpoint paths with `{scenario}` in them (`out/ckpt/cem_{scenario}.pt`);
    both become that scenario's path (`resolve_candidates`). Everything else is passed
    on unchanged.

    Raises:
        ValueError: a learned algorithm without a checkpoint shipped for `scenario`.
    """
    specs = options.get("candidates")
    if name != "lookahead" or specs is None:
        return dict(options)
    return {**options, "candidates": resolve_candidates(specs, scenario)}


def controller_for(name: str, cfg: Any, scenario: str, shield_options: dict[str, Any] | None = None,
                   options: dict[str, dict[str, Any]] | None = None) -> TensorDictModuleBase:
    """The registered controller `name` for an env config, with `options[name]` (its
    keyword arguments, `controller_options_for` `scenario`) and, for the lookahead
    planner's simulation, `shield_options` unless `options[name]` gives its own."""
    return make_controller(name, cfg, **{"shield_options": shield_options, **controller_options_for(
        name, scenario, (options or {}).get(name, {}))})


def controller_for_name(algo: str, cfg: Any, scenario: str,
                        options: dict[str, dict[str, Any]] | None = None) -> TensorDictModuleBase:
    """The controller named `algo` (`NAME` or `NAME+shield`, whose planner simulates
    behind `controller_shield`) for an env config (`controller_for`)."""
    shield = controller_shield() if algo.endswith(SHIELD_SUFFIX) else None
    return controller_for(algo.removesuffix(SHIELD_SUFFIX), cfg, scenario, shield, options)


def controller_variants() -> list[str]:
    """Every registered controller, unshielded (`NAME`) and behind the shield
    (`NAME+shield`): the controllers Table I evaluates without a checkpoint."""
    return [n + suffix for n in controller_names() for suffix in ("", SHIELD_SUFFIX)]
