"""The one registry pattern of the package: a plain `dict` from a name to a class, and the
three operations every registry does the same way.

The algorithms (`safe_coverage.algorithms.ALGORITHMS`), the QP backends
(`safe_coverage.shield.backends`) and the controllers (`safe_coverage.policies.CONTROLLERS`)
are each one `dict[str, type]` in their own package, so mapping access works as for any
dict (`REGISTRY[name]`, `name in REGISTRY`, `dict(REGISTRY)`). Each package's `register_*`,
`get_*` / `make_*` and `*_names` functions go through `register`, `lookup` and `names`
here: a name taken by another class is refused, and an unknown name fails with one line
that lists the registered ones.

Examples:
    >>> from safe_coverage._registry import lookup, names, register
    >>> SHAPES: dict[str, type] = {}
    >>> @register(SHAPES, "square", kind="shape")
    ... class Square: ...
    >>> _ = register(SHAPES, "disc", type("Disc", (), {}), kind="shape")
    >>> names(SHAPES)
    ['disc', 'square']
    >>> lookup(SHAPES, "square", kind="shape") is Square
    True
    >>> lookup(SHAPES, "cube", kind="shape")
    Traceback (most recent call last):
    ...
    ValueError: unknown shape 'cube'; available: ['disc', 'square']
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, MutableMapping
from typing import TypeVar

__all__ = ["register", "lookup", "names"]

T = TypeVar("T")


def _qualified(obj: object) -> str:
    return f"{getattr(obj, '__module__', '?')}.{getattr(obj, '__qualname__', repr(obj))}"


def register(
    table: MutableMapping[str, T],
    name: str,
    obj: T | None = None,
    *,
    kind: str,
    overwrite: bool = False,
) -> T | Callable[[T], T]:
    """Add `obj` to `table` under `name`; without `obj`, a decorator that does.

    Registering the same class again (or the same class of a re-imported module) is a
    no-op replacement; another class under a taken name needs `overwrite=True`.

    Args:
        table: the registry (a plain dict).
        name: the registry name.
        obj: the class to register; `None`: return a class decorator.
        kind: what the registry holds, for messages (`"algorithm"`, `"QP backend"`).
        overwrite: replace another class of that name instead of raising.

    Returns:
        `obj` (or the decorator, which returns the class it decorates).

    Raises:
        ValueError: `name` is taken by another class and `overwrite` is false.
    """

    def add(item: T) -> T:
        old = table.get(name)
        if old is not None and not overwrite and _qualified(old) != _qualified(item):
            raise ValueError(f"{kind} {name!r} is already registered ({getattr(old, '__qualname__', old)}); "
                             "pass overwrite=True to replace it")
        table[name] = item
        return item

    return add if obj is None else add(obj)


def names(table: Mapping[str, object]) -> list[str]:
    """The registered names, sorted."""
    return sorted(table)


def lookup(
    table: Mapping[str, T],
    name: str,
    *,
    kind: str,
    unavailable: Mapping[str, str] | None = None,
) -> T:
    """The entry registered as `name`.

    Args:
        table: the registry.
        name: the name asked for.
        kind: what the registry holds, for the message.
        unavailable: names known but not usable here, with the reason (a backend whose
            solver did not import); the message gives the reason.

    Raises:
        ValueError: one line: `unknown KIND 'name'; available: [...]` (and why the
            unavailable ones are missing), or `KIND 'name' is not available here: REASON`.
    """
    if name in table:
        return table[name]
    missing = dict(unavailable or {})
    if name in missing:
        msg = f"{kind} {name!r} is not available here: {missing[name]}; available: {names(table)}"
    else:
        msg = f"unknown {kind} {name!r}; available: {names(table)}"
        if missing:
            msg += "; not importable here: " + "; ".join(f"{k}: {v}" for k, v in missing.items())
    raise ValueError(msg)
