"""The one validator of the shield's numeric arguments.

Every constructor of the shield (the transform, the dynamics, the builders, the
backends) checks its numbers here, so a bad value fails the same way everywhere: at
construction time, with the owner, the argument and what is accepted.
"""

from __future__ import annotations

import math

__all__ = ["check_positive", "check_int"]


def check_positive(owner: str, name: str, value: float, *, allow_zero: bool = False) -> float:
    """A finite number `> 0` (`>= 0` with `allow_zero`), returned as `float`.

    Args:
        owner: who asks (the class name), for the message.
        name: the argument's name.
        value: the value to check (`bool` is rejected).
        allow_zero: accept `0`.

    Raises:
        ValueError: naming `owner.name`, the value and what is accepted.

    Examples:
        >>> check_positive("DoubleIntegrator", "dt", 0.5)
        0.5
        >>> check_positive("CBFShield", "qp_tightening", 0, allow_zero=True)
        0.0
    """
    kind = "non-negative" if allow_zero else "positive"
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, float))
        or not math.isfinite(value)
        or value < 0
        or (value == 0 and not allow_zero)
    ):
        raise ValueError(f"{owner}.{name}={value!r}: must be a {kind} finite number")
    return float(value)


def check_int(owner: str, name: str, value: int, *, minimum: int) -> int:
    """An integer `>= minimum` (`bool` is rejected).

    Raises:
        ValueError: naming `owner.name`, the value and the accepted range.

    Examples:
        >>> check_int("CBFShield", "n_agents", 4, minimum=1)
        4
    """
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{owner}.{name}={value!r}: must be an integer >= {minimum}")
    return value
