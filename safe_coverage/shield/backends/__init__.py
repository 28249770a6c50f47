"""Registry of batched QP backends.

Every backend is a `QPBackend` subclass in its own module. The registry is the package's
one registry pattern (`safe_coverage._registry`: a dict of name -> class, one
`register` / `lookup` / `names`, as for algorithms and controllers). The built-in ones are
listed once in `_BUILTIN` (`name -> "module:Class"`) and registered by one loop
the first time the registry is consulted, because their native solvers are optional. A backend whose module or native solver fails
to import is *not* an error: it is recorded in `unavailable_backends` with the
import error's text, and `get_backend` reports that text if you ask for it.

Examples:
    >>> from safe_coverage.shield.backends import available_backends, get_backend
    >>> "torch" in available_backends()
    True
    >>> backend = get_backend("daqp")
    >>> backend.name
    'daqp'
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from safe_coverage import _registry
from safe_coverage.shield.backends.base import QPBackend, RawSolution

__all__ = [
    "QPBackend",
    "RawSolution",
    "register_backend",
    "get_backend",
    "available_backends",
    "unavailable_backends",
]

#: Built-in backends: registry name -> `"module:Class"` (module relative to this package).
_BUILTIN: dict[str, str] = {
    "torch": ".torch_backend:TorchBackend",
    "native": ".native:NativeBackend",
    "proxqp-batch": ".proxqp_batch:ProxQPBatchBackend",
    "daqp": ".qpsolvers_backend:DAQPBackend",
    "proxqp": ".qpsolvers_backend:ProxQPBackend",
    "piqp": ".qpsolvers_backend:PIQPBackend",
    "osqp": ".qpsolvers_backend:OSQPBackend",
    "clarabel": ".qpsolvers_backend:ClarabelBackend",
}

_REGISTRY: dict[str, type[QPBackend]] = {}
_UNAVAILABLE: dict[str, str] = {}
_loaded = False


def _load_builtins() -> None:
    """Import every built-in backend once, keeping the reason of each failure."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    for name, target in _BUILTIN.items():
        module_name, _, class_name = target.partition(":")
        try:
            cls = getattr(importlib.import_module(module_name, __name__), class_name)
            cls.check_available()
        except ImportError as exc:  # a missing optional solver: remember why
            _UNAVAILABLE[name] = f"{type(exc).__name__}: {exc}"
            continue
        _REGISTRY.setdefault(name, cls)


def register_backend(
    name: str, cls: type[QPBackend] | None = None, *, overwrite: bool = False
) -> type[QPBackend] | Callable[[type[QPBackend]], type[QPBackend]]:
    """Add a backend class to the registry (a call, or without `cls` a class decorator).

    Args:
        name: registry name (what `get_backend` takes).
        cls: a `QPBackend` subclass; its `name` is set to `name` if empty. `None`:
            return a decorator that registers the class it decorates.
        overwrite: replace an existing entry of that name instead of raising.

    Returns:
        `cls` (or the decorator).

    Raises:
        TypeError: if `cls` is not a `QPBackend` subclass.
        ValueError: if `name` is taken and `overwrite` is false.

    Examples:
        >>> from safe_coverage.shield.backends import register_backend, get_backend
        >>> from safe_coverage.shield.backends.torch_backend import TorchBackend
        >>> class MyTorch(TorchBackend):
        ...     name = "my-torch"
        >>> _ = register_backend("my-torch", MyTorch)
        >>> get_backend("my-torch").name
        'my-torch'
    """
    if cls is None:
        return lambda c: register_backend(name, c, overwrite=overwrite)
    _load_builtins()
    if not (isinstance(cls, type) and issubclass(cls, QPBackend)):
        raise TypeError(f"register_backend({name!r}, ...) needs a QPBackend subclass, got {cls!r}")
    _registry.register(_REGISTRY, name, cls, kind="QP backend", overwrite=overwrite)
    if not getattr(cls, "name", ""):
        cls.name = name
    _UNAVAILABLE.pop(name, None)
    return cls


def available_backends() -> list[str]:
    """Names of the backends that imported and can run here, in registry order.

    Returns:
        A list of names accepted by `get_backend`.
    """
    _load_builtins()
    return list(_REGISTRY)


def unavailable_backends() -> dict[str, str]:
    """Backends that failed to import, with the import error's text.

    Returns:
        `{name: "ImportError: ..."}`; empty when everything imported.
    """
    _load_builtins()
    return dict(_UNAVAILABLE)


def get_backend(name: str, **settings: Any) -> QPBackend:
    """Instantiate a registered backend.

    Args:
        name: a name from `available_backends`.
        **settings: backend settings (see each backend's `default_settings`).

    Returns:
        A ready `QPBackend`.

    Raises:
        ValueError: if `name` is unknown or its solver did not import (the message
            lists the available backends and why the others are missing), or if a
            setting is unknown (the message lists the valid ones).

    Examples:
        >>> from safe_coverage.shield.backends import get_backend
        >>> get_backend("torch", compile=False).settings["compile"]
        False
    """
    _load_builtins()
    cls = _registry.lookup(_REGISTRY, name, kind="QP backend", unavailable=_UNAVAILABLE)
    return cls(**settings)
