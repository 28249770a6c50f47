"""The one registry pattern: algorithms, QP backends and controllers register, look up and
list their names the same way (`safe_coverage._registry`)."""

from __future__ import annotations

import pytest

from safe_coverage import _registry
from safe_coverage.algorithms import ALGORITHMS, algorithm_names, get_algorithm
from safe_coverage.policies import CONTROLLERS, controller_names, make_controller
from safe_coverage.policies.registry import register_controller
from safe_coverage.shield import backends
from safe_coverage.shield.backends import available_backends, get_backend, register_backend
from safe_coverage.shield.backends.torch_backend import TorchBackend


def test_register_as_call_and_decorator_lookup_and_names():
    table: dict[str, type] = {}
    a = type("A", (), {})
    assert _registry.register(table, "a", a, kind="thing") is a

    @_registry.register(table, "b", kind="thing")
    class B: ...

    assert table == {"a": a, "b": B} and _registry.names(table) == ["a", "b"]
    assert _registry.lookup(table, "b", kind="thing") is B
    with pytest.raises(ValueError, match=r"^unknown thing 'c'; available: \['a', 'b'\]$"):
        _registry.lookup(table, "c", kind="thing")


def test_a_taken_name_is_refused_unless_overwritten_the_same_class_is_not():
    table: dict[str, type] = {}
    a, other = type("A", (), {}), type("Other", (), {})
    _registry.register(table, "a", a, kind="thing")
    _registry.register(table, "a", a, kind="thing")  # the same class again: fine
    with pytest.raises(ValueError, match="thing 'a' is already registered .*overwrite=True"):
        _registry.register(table, "a", other, kind="thing")
    _registry.register(table, "a", other, kind="thing", overwrite=True)
    assert table["a"] is other


def test_unavailable_entries_are_named_with_their_reason():
    table = {"x": int}
    why = {"y": "ImportError: no y"}
    with pytest.raises(ValueError, match=r"^thing 'y' is not available here: ImportError: no y; "
                                         r"available: \['x'\]$"):
        _registry.lookup(table, "y", kind="thing", unavailable=why)
    with pytest.raises(ValueError, match=r"unknown thing 'z'.*not importable here: y: ImportError"):
        _registry.lookup(table, "z", kind="thing", unavailable=why)


def test_the_three_registries_answer_in_one_shape():
    """Each is a plain dict (mapping access) behind the same names and message."""
    assert isinstance(ALGORITHMS, dict) and isinstance(CONTROLLERS, dict)
    assert algorithm_names() == sorted(ALGORITHMS) and get_algorithm("marlsp") is ALGORITHMS["marlsp"]
    assert controller_names() == sorted(CONTROLLERS)
    assert set(available_backends()) == set(backends._REGISTRY)
    for fail in (lambda: get_algorithm("nope"), lambda: get_backend("nope"),
                 lambda: make_controller("nope", None)):
        with pytest.raises(ValueError, match=r"unknown .* 'nope'; available: \["):
            fail()


def test_register_backend_and_register_controller_work_as_decorators(monkeypatch):
    monkeypatch.setattr(backends, "_REGISTRY", dict(backends._REGISTRY))

    @register_backend("deco-torch")
    class DecoTorch(TorchBackend):
        name = "deco-torch"

    assert isinstance(get_backend("deco-torch"), DecoTorch)

    monkeypatch.setattr("safe_coverage.policies.registry.CONTROLLERS", dict(CONTROLLERS))
    from safe_coverage.policies import registry

    greedy = CONTROLLERS["greedy"]

    @register_controller("greedy-too")
    class GreedyToo(greedy): ...

    assert registry.CONTROLLERS["greedy-too"] is GreedyToo and "greedy-too" in registry.controller_names()
    assert "greedy-too" not in CONTROLLERS  # the shipped registry is untouched
    with pytest.raises(ValueError, match="controller 'greedy' is already registered"):
        register_controller("greedy", GreedyToo)
