"""`torch.compile` with a fallback to eager: the one helper the shield and the torch
backend compile their kernels with.

A kernel is compiled lazily, on its first call, and cached under a key. If compilation
fails (the errors surface on the first call) the failure is recorded, one
`RuntimeWarning` is issued, and the key runs eager from then on. On a CPU the scalar C++
code generation is used (`cpp.simdlen = 1`, scoped to these kernels through `options`;
the process-wide inductor config is left alone): the vectorised one failed on such
kernels on torch 2.13.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import torch

__all__ = ["CompileCache"]


class CompileCache:
    """Compiled versions of functions, by key, each falling back to eager once it fails.

    Args:
        message: the warning on a failure, formatted with `key` and `error` (the
            exception's type and text, cut to 300 characters).
        dynamic: `torch.compile(dynamic=...)`.

    A cache pickles and deep-copies without its compiled functions (they are not
    picklable; a copy compiles again on first use) but with its record of failures.

    Examples:
        >>> cache = CompileCache("the {key!r} kernel failed; running eager ({error})")
        >>> fn = cache.get("double", lambda x: 2 * x)  # compiled on its first call
        >>> sorted(cache.compiled), cache.failed
        (['double'], {})
    """

    def __init__(self, message: str, *, dynamic: bool | None = None) -> None:
        self.message = message
        self.dynamic = dynamic
        self.compiled: dict[str, Callable[..., Any]] = {}
        self.failed: dict[str, str] = {}

    def __getstate__(self) -> dict[str, Any]:
        state = dict(self.__dict__)
        state["compiled"] = {}
        return state

    def get(self, key: str, fn: Callable[..., Any], *, cpu: bool = True) -> Callable[..., Any]:
        """`fn` compiled (on first use), or `fn` itself once compiling `key` failed.

        Args:
            key: the cache key (one compiled function per key).
            fn: the eager function.
            cpu: the kernel runs on a CPU (then the scalar C++ code generation is used).
        """
        if key in self.failed:
            return fn
        compiled = self.compiled.get(key)
        if compiled is None:
            options = {"cpp.simdlen": 1} if cpu else None
            compiled = torch.compile(fn, dynamic=self.dynamic, options=options)
            self.compiled[key] = compiled

        def call(*args: Any) -> Any:
            if key in self.failed:
                return fn(*args)
            try:
                return compiled(*args)
            except Exception as err:  # compilation errors surface on the first call
                self.failed[key] = f"{type(err).__name__}: {err}"
                warnings.warn(
                    self.message.format(key=key, error=self.failed[key][:300]),
                    RuntimeWarning,
                    stacklevel=3,
                )
                return fn(*args)

        return call
