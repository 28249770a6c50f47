"""The registry of non-learned controllers by name, and `make_controller`, which builds
one with its keyword options checked.

`CONTROLLERS` is the package's one registry pattern (`safe_coverage._registry`: a dict of
name -> class, one `register` / `lookup` / `names`, as for algorithms and QP backends).

`safe_coverage.policies` fills `CONTROLLERS` with the shipped controllers when it is
imported; this module imports none of them, so that a controller's own module (the
lookahead planner's candidate rules) can read the registry without an import circle.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from tensordict.nn import TensorDictModuleBase

from .. import _registry
from ..envs.config import CoverageConfig

__all__ = ["CONTROLLERS", "controller_names", "make_controller", "register_controller"]

CONTROLLERS: dict[str, type[TensorDictModuleBase]] = {}
"""Registered controllers by name (add one with `register_controller`, which refuses a
taken name, or `CONTROLLERS[name] = cls`)."""


def register_controller(
    name: str, cls: type[TensorDictModuleBase] | None = None, *, overwrite: bool = False
) -> type[TensorDictModuleBase] | Callable[[type[TensorDictModuleBase]], type[TensorDictModuleBase]]:
    """Register the controller class `cls` (built as `cls(config, **options)`) as `name`; without
    `cls`, a class decorator that does.

    Raises:
        ValueError: `name` is taken by another class and `overwrite` is false.
    """
    return _registry.register(CONTROLLERS, name, cls, kind="controller", overwrite=overwrite)


def controller_names() -> list[str]:
    """The registered controller names, sorted."""
    return _registry.names(CONTROLLERS)


def make_controller(name: str, config: CoverageConfig, **options: Any) -> TensorDictModuleBase:
    """The controller registered as `name` for `config`, with keyword `options`.

    Options a controller does not take are dropped only if they are `shield_options`
    (which only the lookahead planner uses, for its simulation env); any other unknown
    option is an error naming the accepted ones.

    Raises:
        ValueError: an unknown name (the message lists the registered ones) or option.
    """
    cls = _registry.lookup(CONTROLLERS, name, kind="controller")
    accepted = [p for p in inspect.signature(cls.__init__).parameters if p not in ("self", "config")]
    opts = dict(options)
    if "shield_options" not in accepted:
        opts.pop("shield_options", None)
    unknown = sorted(set(opts) - set(accepted))
    if unknown:
        raise ValueError(f"controller {name!r}: unknown option(s) {unknown}; accepted: {sorted(accepted)}")
    return cls(config, **opts)
