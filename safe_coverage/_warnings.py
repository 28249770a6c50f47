"""Warnings that point at the user's line, not at the library's internals."""

from __future__ import annotations

import sys
import warnings

__all__ = ["warn_at_caller"]

_SKIP = ("safe_coverage", "dataclasses")


def _internal(frame) -> bool:
    # the package, the dataclasses machinery (`replace`) and the code dataclasses
    # generate (`__init__` lives in "<string>")
    module = frame.f_globals.get("__name__", "")
    return (frame.f_code.co_filename.startswith("<")
            or any(module == m or module.startswith(m + ".") for m in _SKIP))


def warn_at_caller(message: str, category: type[Warning] = UserWarning) -> None:
    """`warnings.warn` with the stack level of the first frame outside safe-coverage.

    A warning raised while validating a config built by `make_config(...)` then names
    the user's file and line, whichever library functions sit in between.
    """
    frame, level = sys._getframe(1), 1
    while frame is not None and _internal(frame):
        frame, level = frame.f_back, level + 1
    warnings.warn(message, category, stacklevel=level + 1)
