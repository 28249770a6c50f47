"""`native`: the dual active set in C, one problem at a time (CPU).

The method is `dual_active_set`'s
(Goldfarb-Idnani on the projection form, same steps, same tolerances), written as a
small C99 kernel (`native_gi.c`) that runs each problem to its own end. The torch
version runs a batch in lock-step, so every problem pays for the slowest one's steps
and each step is a handful of batched kernels; here a problem costs only its own steps. The batch is split
over `threads` worker threads (the ctypes call releases the GIL).

The kernel is compiled on first use with the system C compiler (`$CC`, else `cc`,
`gcc` or `clang`; `-O3`, with `-march=native` where the compiler accepts it)
into a per-user cache keyed by the source and the flags (`$SAFE_COVERAGE_CACHE`,
else `~/.cache/safe_coverage`), and loaded with `ctypes`. Without a compiler the
backend is listed as unavailable with the reason. It is CPU-only and float64: other
problems are copied to CPU float64 and the answer is copied back.

Two row layouts: dense rows (`native_dual_active_set`, what the backend's
`solve` uses), and the joint CBF shield's compact rows (`native_compact`: a row
`g_r . (d_ia + sb_r d_ib)` over `2 N` inputs), which the shield calls directly so
its rows are never made dense.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor

from safe_coverage.shield._checks import check_int
from safe_coverage.shield.backends.base import QPBackend, RawSolution
from safe_coverage.shield.backends.kernels.projection import (
    default_tol,
    from_projection,
    projection_form,
    unit_rows,
)
from safe_coverage.shield.qp import QPProblem, QPStatus

if TYPE_CHECKING:
    from safe_coverage.shield.solve import SolveStrategy

__all__ = ["NativeBackend", "native_available", "native_compact", "native_dual_active_set"]

_SOURCE = Path(__file__).with_name("native_gi.c")
# the kernel's status codes (GI_SOLVED ... in native_gi.c) are QPStatus's values
assert [int(s) for s in QPStatus][:4] == [0, 1, 2, 3]
#: Largest number of variables the kernel accepts (its stack arrays).
NMAX = 32
_LIB: ctypes.CDLL | None = None
_ERR: str | None = None
_LOCK = threading.Lock()
_POOL: ThreadPoolExecutor | None = None
_POOL_SIZE = 0
#: Below this many problems per thread the batch is not split.
_MIN_CHUNK = 64


def _cache_dir() -> Path:
    """`$SAFE_COVERAGE_CACHE`, else `~/.cache/safe_coverage`; where that cannot be
    written (a read-only home), a private temp folder (`0700`, owned by this user)."""
    root = os.environ.get("SAFE_COVERAGE_CACHE")
    path = Path(root) if root else Path.home() / ".cache" / "safe_coverage"
    try:
        path.mkdir(parents=True, exist_ok=True)
        if os.access(path, os.W_OK):
            return path
    except OSError:
        pass
    uid = os.getuid() if hasattr(os, "getuid") else 0
    fallback = Path(tempfile.gettempdir()) / f"safe_coverage_{uid}"
    fallback.mkdir(mode=0o700, exist_ok=True)
    if hasattr(os, "getuid") and fallback.stat().st_uid != uid:  # not ours: never load from it
        return Path(tempfile.mkdtemp(prefix="safe_coverage_"))
    return fallback


def _cpu_tag() -> str:
    """What `-march=native` builds for: the CPU's feature flags where the OS lists them
    (a cache shared by machines with other CPUs must not load a build it cannot run)."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("flags", "Features")):
                    return line.strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _compiler() -> str | None:
    cc = os.environ.get("CC")
    if cc and shutil.which(cc.split()[0]):
        return cc
    for name in ("cc", "gcc", "clang"):
        if shutil.which(name):
            return name
    return None


def _build(cc: str, flags: list[str], out: Path) -> None:
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    try:
        cmd = [*cc.split(), *flags, "-shared", "-fPIC", "-std=c99", str(_SOURCE), "-o", tmp, "-lm"]
        subprocess.run(cmd, check=True, capture_output=True, text=True, timeout=120)
        os.replace(tmp, out)  # atomic: concurrent builders never load a partial file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _load() -> ctypes.CDLL:
    """The compiled kernel (built on first use, cached); raises `ImportError` with why not."""
    global _LIB, _ERR
    if _LIB is not None:
        return _LIB
    with _LOCK:
        if _LIB is not None:
            return _LIB
        if _ERR is not None:
            raise ImportError(_ERR)
        cc = _compiler()
        if cc is None:
            _ERR = "native QP kernel: no C compiler found ($CC, cc, gcc or clang)"
            raise ImportError(_ERR)
        src = _SOURCE.read_bytes()
        errors = []
        for flags in (["-O3", "-march=native"], ["-O3"]):
            tag = hashlib.sha256(
                src + " ".join([cc, *flags, platform.machine(), sys.platform, _cpu_tag()]).encode()
            ).hexdigest()[:16]
            out = _cache_dir() / f"native_gi_{tag}.so"
            try:
                if not out.exists():
                    _build(cc, flags, out)
                lib = ctypes.CDLL(str(out))
                break
            except (OSError, subprocess.SubprocessError) as err:
                detail = getattr(err, "stderr", "") or str(err)
                errors.append(f"{cc} {' '.join(flags)}: {detail.strip()[:300]}")
        else:
            _ERR = "native QP kernel: compilation failed: " + " | ".join(errors)
            raise ImportError(_ERR)
        p = ctypes.c_void_p
        lib.gi_batch.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int, ctypes.c_int]
        lib.gi_batch.argtypes += [ctypes.c_int] + [p] * 9 + [ctypes.c_double, ctypes.c_int]
        lib.gi_batch.argtypes += [p] * 5
        lib.gi_batch.restype = ctypes.c_int
        _LIB = lib
        return lib


def native_available() -> tuple[bool, str]:
    """`(True, "")` if the kernel compiles and loads here, else `(False, why)`."""
    try:
        _load()
    except ImportError as err:
        return False, str(err)
    return True, ""


def _forget_pool() -> None:
    """In a forked child the pool's worker threads do not exist: start a new one there."""
    global _POOL, _POOL_SIZE
    _POOL, _POOL_SIZE = None, 0


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def _pool(threads: int) -> ThreadPoolExecutor:
    global _POOL, _POOL_SIZE
    if _POOL is None or _POOL_SIZE < threads:
        if _POOL is not None:
            _POOL.shutdown(wait=False)
        _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="safe-coverage-gi")
        _POOL_SIZE = threads
    return _POOL


def _ptr(t: Tensor | None) -> int | None:
    return None if t is None else t.data_ptr()


def _run(
    n: int,
    m: int,
    *,
    A: Tensor | None,
    g: Tensor | None,
    ia: Tensor | None,
    ib: Tensor | None,
    sb: Tensor | None,
    b: Tensor,
    y0: Tensor,
    tol: Tensor,
    blocked: Tensor | None,
    lin_tol: float,
    cap: int,
    want_mu: bool,
    threads: int | None,
) -> tuple[Tensor, Tensor | None, Tensor, Tensor]:
    """Call the kernel on contiguous CPU float64 tensors (split over threads)."""
    lib = _load()
    L = y0.shape[0]
    y = torch.empty(L, n, dtype=torch.float64)
    mu = torch.empty(L, m, dtype=torch.float64) if want_mu else None
    status = torch.empty(L, dtype=torch.int64)
    steps = torch.empty(L, dtype=torch.int64)
    scratch = torch.empty(L, max(m, 1), dtype=torch.int8)
    args = (
        n,
        m,
        int(g is not None),
        _ptr(A),
        _ptr(g),
        _ptr(ia),
        _ptr(ib),
        _ptr(sb),
        _ptr(b),
        _ptr(y0),
        _ptr(tol),
        _ptr(blocked),
        float(lin_tol),
        int(cap),
        _ptr(scratch),
        _ptr(y),
        _ptr(mu),
        _ptr(status),
        _ptr(steps),
    )
    T = max(1, threads if threads is not None else torch.get_num_threads())
    T = min(T, max(1, L // _MIN_CHUNK))
    if T == 1:
        rc = lib.gi_batch(0, L, *args)
        codes = [rc]
    else:
        edges = [L * k // T for k in range(T + 1)]
        futures = [_pool(T).submit(lib.gi_batch, edges[k], edges[k + 1], *args) for k in range(T)]
        codes = [f.result() for f in futures]
    if any(c != 0 for c in codes):
        raise ValueError(f"native QP kernel: n={n} variables is outside 1..{NMAX}")
    return y, mu, status, steps


def _f64(t: Tensor) -> Tensor:
    return t.detach().to(device="cpu", dtype=torch.float64).contiguous()


def native_dual_active_set(
    y0: Tensor,
    A: Tensor,
    b: Tensor,
    *,
    max_iter: int | None = None,
    feas_tol: float | None = None,
    threads: int | None = None,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """`dual_active_set` in C.

    Same arguments, tolerances and returns `(y, mu, status, steps)` (on `y0`'s device
    and dtype), plus `threads` (`None`: `torch.get_num_threads()`). Solved in
    float64 on the CPU.

    Examples:
        >>> import torch
        >>> y0 = torch.tensor([[2.0, 2.0, 0.0]], dtype=torch.float64)
        >>> A = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]], dtype=torch.float64)
        >>> y, mu, status, steps = native_dual_active_set(y0, A, torch.ones(1, 2, dtype=torch.float64))
        >>> y.tolist(), mu.tolist(), status.tolist(), steps.tolist()
        ([[1.0, 1.0, 0.0]], [[1.0, 1.0]], [0], [2])
    """
    B, m, n = A.shape
    dtype, dev = y0.dtype, y0.device
    if n > NMAX:
        raise ValueError(
            f"native_dual_active_set: n={n} variables; the kernel takes at most {NMAX}"
        )
    y0c, Ac, bc = _f64(y0), _f64(A), _f64(b)
    if m == 0:
        zero = torch.zeros(B, dtype=torch.long, device=dev)
        return y0.clone(), A.new_zeros(B, 0), zero + int(QPStatus.SOLVED), zero
    tol_rel = feas_tol if feas_tol is not None else default_tol(dtype, 1e-9, 1e-5)
    lin_tol = default_tol(dtype, 1e-10, 1e-5)
    cap = max_iter if max_iter is not None else 4 * (n + 8)
    An, bn, inv, nonzero, const_infeasible, tol = unit_rows(y0c, Ac, bc, tol_rel)
    y, mu, status, steps = _run(
        n,
        m,
        A=An.contiguous(),
        g=None,
        ia=None,
        ib=None,
        sb=None,
        b=bn.contiguous(),
        y0=y0c,
        tol=tol.contiguous(),
        blocked=(~nonzero).to(torch.int8).contiguous(),
        lin_tol=lin_tol,
        cap=cap,
        want_mu=True,
        threads=threads,
    )
    status = torch.where(const_infeasible, int(QPStatus.INFEASIBLE), status)
    y = torch.where(const_infeasible.unsqueeze(-1), y0c, y)
    mu = torch.where(const_infeasible.unsqueeze(-1), 0.0, mu * inv).clamp_min(0.0)
    return y.to(dev, dtype), mu.to(dev, dtype), status.to(dev), steps.to(dev)


def native_compact(
    y0: Tensor,
    g: Tensor,
    s: Tensor,
    ia: Tensor,
    ib: Tensor,
    sb: Tensor,
    tol: Tensor,
    *,
    max_iter: int | None = None,
    threads: int | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """The projection `argmin_d |d - y0|^2` s.t. `g_r . (d_ia + sb_r d_ib) <= s_r`.

    The joint shield's rows, never made dense: `y0 [L, 2N]`, unit rows
    `g [L, m, 2]` (unit norm over the joint input), slack `s [L, m]` (an inactive row
    at `+1e300` is never violated), the layout `ia, ib, sb [m]` shared by the batch,
    and the feasibility tolerance `tol [L]`.

    Returns:
        `(d [L, 2N], status [L], steps [L])` (`status`: `QPStatus` codes).
    """
    L, n = y0.shape
    m = s.shape[1]
    cap = max_iter if max_iter is not None else 4 * (n + 8)
    dev, dtype = y0.device, y0.dtype
    if m == 0:
        zero = torch.zeros(L, dtype=torch.long, device=dev)
        return y0.clone(), zero + int(QPStatus.SOLVED), zero
    d, _, status, steps = _run(
        n,
        m,
        A=None,
        g=_f64(g),
        ia=ia.detach().to("cpu", torch.int64).contiguous(),
        ib=ib.detach().to("cpu", torch.int64).contiguous(),
        sb=_f64(sb),
        b=_f64(s),
        y0=_f64(y0),
        tol=_f64(tol),
        blocked=None,
        lin_tol=default_tol(torch.float64, 1e-10, 1e-5),
        cap=cap,
        want_mu=False,
        threads=threads,
    )
    return d.to(dev, dtype), status.to(dev), steps.to(dev)


class NativeBackend(QPBackend):
    """The dual active set in C (`native_dual_active_set`), CPU, float64.

    Any convex QP with `n <= 32` variables, through the torch backend's projection
    form (`projection_form`); the
    decentralized 2-variable QPs too. The joint `CBFShield`
    calls the kernel on its compact rows directly (`native_compact`).

    Args:
        feas_tol: feasibility tolerance on unit-norm rows (`None`: 1e-9 float64,
            1e-5 float32), relative to the problem's scale.
        max_iter: step cap per problem (`None`: `4 (n + 8)`).
        threads: worker threads (`None`: `torch.get_num_threads()`).

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.qp import QPProblem
        >>> G = torch.tensor([[[1.0, 1.0]]])
        >>> h = torch.tensor([[1.0]])
        >>> sol = NativeBackend().solve(QPProblem.projection(torch.tensor([[1.0, 1.0]]), G, h))
        >>> sol.x, sol.status
        (tensor([[0.5000, 0.5000]]), tensor([0]))
    """

    name = "native"
    batched = True
    default_settings: ClassVar[dict[str, Any]] = {
        "feas_tol": None,
        "max_iter": None,
        "threads": None,
    }
    iteration_caps: ClassVar[dict[str, bool]] = {"max_iter": True}

    def __init__(self, **settings: Any) -> None:
        super().__init__(**settings)
        if self.settings["threads"] is not None:
            check_int("NativeBackend", "threads", self.settings["threads"], minimum=1)

    @classmethod
    def check_available(cls) -> None:
        _load()

    def solve_strategy(self, mode: str, *, n_agents: int, compile: bool) -> SolveStrategy | None:
        """Joint: the kernel on the shield's compact rows (`NativeCompact`); decentralized:
        the shield's constraint generation over `solve`."""
        if mode != "joint":
            return None
        from safe_coverage.shield.backends.native_strategy import NativeCompact

        return NativeCompact(self, n_agents=n_agents)

    def _solve(self, problem: QPProblem) -> RawSolution:
        n = problem.n_vars
        if n > NMAX:
            raise ValueError(f"NativeBackend solves at most {NMAX} variables, got n={n}")
        in_dtype = problem.P.dtype
        problem = problem.to(dtype=torch.float64)
        y0, A, L, chol_ok = projection_form(problem.P, problem.q, problem.G)
        y, z, status, steps = native_dual_active_set(
            y0,
            A,
            problem.h,
            max_iter=self.settings["max_iter"],
            feas_tol=self.settings["feas_tol"],
            threads=self.settings["threads"],
        )
        x = from_projection(y, L)
        status = torch.where(chol_ok, status, torch.full_like(status, int(QPStatus.ERROR)))
        info = {"method": "native-active-set", "iterations": steps}
        return RawSolution(x.to(in_dtype), status, z.to(in_dtype), info)
