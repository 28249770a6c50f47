"""QP backends: agreement with a tight reference, status contract, registry errors."""

from __future__ import annotations

import itertools
import os
import sys
import warnings

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from safe_coverage.shield import backends as registry
from safe_coverage.shield.backends import (
    QPBackend,
    RawSolution,
    available_backends,
    get_backend,
    register_backend,
    unavailable_backends,
)
from safe_coverage.shield.backends import torch_backend as tb
from safe_coverage.shield.backends.kernels import enumeration
from safe_coverage.shield.qp import QPProblem, QPStatus

BACKENDS = available_backends()
LOOP_BACKENDS = [b for b in BACKENDS if b != "torch"]
#: max |x - x_ref| allowed per backend (exact / active-set / IPM+polish vs iterative).
TOL = {"torch": 1e-6, "daqp": 1e-6}
ITERATIVE_TOL = 1e-5
SHAPES = [(2, 0), (2, 1), (2, 5), (2, 20), (8, 10), (8, 60)]


def reference():
    """DAQP at 1e-12 tolerances: the tight reference every backend must agree with."""
    return get_backend("daqp", primal_tol=1e-12, dual_tol=1e-12)


def make_projection(
    B: int,
    n: int,
    m: int,
    *,
    seed: int = 0,
    dtype: torch.dtype = torch.float64,
    inactive: float = 0.0,
    margin: tuple[float, float] = (0.0, 1.0),
) -> QPProblem:
    """Shield-shaped projection QPs that are feasible by construction.

    A known point ``u0`` (the "stop action") satisfies every row with slack drawn from
    ``margin``; the nominal action is far away, so rows are typically active.
    Inactive rows hold large garbage values that must be ignored.
    """
    g = torch.Generator().manual_seed(seed)
    u0 = 0.5 * torch.randn(B, n, generator=g, dtype=dtype)
    G = torch.randn(B, m, n, generator=g, dtype=dtype)
    lo, hi = margin
    h = (
        (G @ u0.unsqueeze(-1)).squeeze(-1)
        + lo
        + (hi - lo) * torch.rand(B, m, generator=g, dtype=dtype)
    )
    u_nom = 2.0 * torch.randn(B, n, generator=g, dtype=dtype)
    mask = torch.rand(B, m, generator=g) >= inactive
    G = torch.where(mask.unsqueeze(-1), G, torch.full_like(G, 1e3))
    h = torch.where(mask, h, torch.full_like(h, -1e3))  # would be infeasible if active
    return QPProblem.projection(u_nom, G, h, mask)


def infeasible_problem(B: int, n: int, dtype: torch.dtype = torch.float64) -> QPProblem:
    """``g.u <= -1`` and ``-g.u <= -1``: no solution."""
    g = torch.Generator().manual_seed(3)
    row = torch.randn(B, 1, n, generator=g, dtype=dtype)
    G = torch.cat([row, -row, torch.randn(B, 2, n, generator=g, dtype=dtype)], 1)
    h = torch.cat([-torch.ones(B, 2, dtype=dtype), 5.0 * torch.ones(B, 2, dtype=dtype)], 1)
    return QPProblem.projection(torch.randn(B, n, generator=g, dtype=dtype), G, h)


def exact_projection_2d(y0: np.ndarray, A: np.ndarray, b: np.ndarray) -> np.ndarray | None:
    """Independent brute force for ``n = 2``: every active set of size <= 2."""
    cands = [y0]
    for i in range(len(b)):
        a = A[i]
        if a @ a > 0:
            cands.append(y0 - a * (a @ y0 - b[i]) / (a @ a))
    for i, j in itertools.combinations(range(len(b)), 2):
        M = A[[i, j]]
        if abs(np.linalg.det(M)) > 1e-12:
            cands.append(np.linalg.solve(M, b[[i, j]]))
    feas = [c for c in cands if len(b) == 0 or (A @ c - b).max() <= 1e-9]
    return min(feas, key=lambda c: ((c - y0) ** 2).sum()) if feas else None


# --------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------


def test_registry_accounts_for_every_builtin():
    assert "torch" in BACKENDS and "daqp" in BACKENDS
    missing = unavailable_backends()
    assert set(BACKENDS).isdisjoint(missing)
    assert set(registry._BUILTIN) <= set(BACKENDS) | set(missing)
    assert all(reason for reason in missing.values())


def test_unknown_backend_lists_available_and_why_others_failed(monkeypatch):
    monkeypatch.setitem(registry._UNAVAILABLE, "fake-solver", "ImportError: No module named 'fake'")
    with pytest.raises(ValueError) as exc:
        get_backend("nope")
    msg = str(exc.value)
    assert "'nope'" in msg
    for name in BACKENDS:
        assert name in msg
    assert "fake-solver" in msg and "No module named 'fake'" in msg
    with pytest.raises(ValueError, match="not available here.*No module named 'fake'"):
        get_backend("fake-solver")


def test_missing_native_solver_is_reported_not_fatal(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTRY", {})
    monkeypatch.setattr(registry, "_UNAVAILABLE", {})
    monkeypatch.setattr(registry, "_loaded", False)
    monkeypatch.setitem(sys.modules, "daqp", None)  # makes `import daqp` fail
    names = registry.available_backends()
    assert "torch" in names and "daqp" not in names
    assert "daqp" in registry.unavailable_backends()
    assert "daqp" in registry.unavailable_backends()["daqp"]
    with pytest.raises(ValueError, match="daqp"):
        registry.get_backend("daqp")


@pytest.mark.parametrize("name", BACKENDS)
def test_unknown_setting_names_the_valid_ones(name):
    backend_cls = type(get_backend(name))
    with pytest.raises(ValueError) as exc:
        get_backend(name, definitely_not_a_setting=1)
    msg = str(exc.value)
    assert "definitely_not_a_setting" in msg
    for key in backend_cls.default_settings:
        assert key in msg


def test_register_backend(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))

    class Half(tb.TorchBackend):
        name = "half-test"

    register_backend("half-test", Half)
    assert "half-test" in available_backends()
    assert isinstance(get_backend("half-test"), Half)
    with pytest.raises(ValueError, match="already registered"):
        register_backend("torch", Half)
    register_backend("torch", Half, overwrite=True)
    with pytest.raises(TypeError):
        register_backend("bad", dict)  # type: ignore[arg-type]


# --------------------------------------------------------------------------------------
# Agreement with the reference
# --------------------------------------------------------------------------------------


def test_reference_matches_independent_brute_force():
    p = make_projection(40, 2, 6, seed=11, inactive=0.3)
    ref = reference().solve(p)
    assert bool(ref.solved.all())
    for b in range(p.batch_size):
        rows = p.mask[b].numpy()
        exact = exact_projection_2d(-p.q[b].numpy(), p.G[b].numpy()[rows], p.h[b].numpy()[rows])
        np.testing.assert_allclose(ref.x[b].numpy(), exact, atol=1e-9)


@pytest.mark.parametrize("n,m", SHAPES)
@pytest.mark.parametrize("name", BACKENDS)
def test_agrees_with_reference(name, n, m):
    B = 256 if name == "torch" else 48
    p = make_projection(B, n, m, seed=100 * n + m, inactive=0.25)
    ref = reference().solve(p)
    assert bool(ref.solved.all())
    sol = get_backend(name).solve(p)
    assert sol.backend == name
    assert sol.x.shape == (B, n) and sol.x.dtype == p.dtype
    assert sol.status.dtype == torch.int64
    assert bool(sol.solved.all()), f"{name} failed on {int((~sol.solved).sum())}/{B} feasible QPs"
    err = (sol.x - ref.x).abs().max().item()
    assert err <= TOL.get(name, ITERATIVE_TOL), f"{name}: max |x - x_ref| = {err:.2e}"
    assert sol.primal_residual is not None and sol.primal_residual.max().item() <= 1e-7
    assert sol.solve_time > 0
    assert sol.z is not None and sol.z.shape == (B, m)
    assert bool((sol.z[~p.mask] == 0).all())
    assert bool((sol.z >= -1e-6).all())
    assert p.dual_residual(sol.x, sol.z).max().item() <= 1e-4


@pytest.mark.parametrize("name", BACKENDS)
def test_inactive_rows_equal_removed_rows(name):
    p = make_projection(24, 2, 8, seed=5)
    mask = torch.ones_like(p.mask)
    mask[:, 5:] = False
    masked = QPProblem(p.P, p.q, p.G, p.h, mask)
    removed = QPProblem(p.P, p.q, p.G[:, :5].contiguous(), p.h[:, :5].contiguous())
    backend = get_backend(name)
    a, b = backend.solve(masked), backend.solve(removed)
    assert bool(a.solved.all()) and bool(b.solved.all())
    torch.testing.assert_close(a.x, b.x, atol=1e-7, rtol=0)


@pytest.mark.parametrize("n", [2, 8])
@pytest.mark.parametrize("name", BACKENDS)
def test_infeasible_is_reported_with_finite_x(name, n):
    bad = infeasible_problem(6, n)
    good = make_projection(6, n, 4, seed=9)
    G = torch.cat([bad.G, good.G], 0)
    h = torch.cat([bad.h, good.h], 0)
    p = QPProblem.projection(torch.cat([-bad.q, -good.q], 0), G, h)
    sol = get_backend(name).solve(p)
    assert bool(torch.isfinite(sol.x).all())
    assert not bool(sol.solved[:6].any()), f"{name} claims an infeasible QP is solved"
    assert bool(sol.solved[6:].all())
    ref = reference().solve(p[6:])
    assert (sol.x[6:] - ref.x).abs().max().item() <= TOL.get(name, ITERATIVE_TOL)


@pytest.mark.parametrize("name", BACKENDS)
def test_nonfinite_data_gives_error_status_and_finite_x(name):
    p = make_projection(4, 2, 3, seed=2)
    G = p.G.clone()
    G[1, 0, 0] = float("nan")
    q = p.q.clone()
    q[2, 1] = float("inf")
    sol = get_backend(name).solve(QPProblem(p.P, q, G, p.h))
    assert bool(torch.isfinite(sol.x).all())
    assert sol.status[1].item() == QPStatus.ERROR and sol.status[2].item() == QPStatus.ERROR
    assert bool(sol.solved[[0, 3]].all())


@pytest.mark.parametrize("name", BACKENDS)
def test_programmer_errors_raise(name):
    p = make_projection(2, 2, 2)
    backend = get_backend(name)
    with pytest.raises(TypeError, match="floating point"):
        backend.solve(QPProblem(p.P.long(), p.q.long(), p.G.long(), p.h.long()))
    with pytest.raises(TypeError, match="dtype"):
        backend.solve(QPProblem(p.P, p.q.float(), p.G, p.h))


@pytest.mark.parametrize(
    "name,key,value",
    [
        ("daqp", "iter_limit", 1),
        ("proxqp", "max_iter", 1),
        ("proxqp-batch", "max_iter", 1),
        ("piqp", "max_iter", 1),
        ("osqp", "max_iter", 1),
        ("clarabel", "max_iter", 1),
        ("torch", "max_iter", 1),
    ],
)
def test_settings_reach_the_solver(name, key, value):
    if name not in BACKENDS:
        pytest.skip(f"{name} unavailable: {unavailable_backends().get(name)}")
    p = make_projection(16, 8, 20, seed=4)
    sol = get_backend(name, **{key: value}).solve(p)
    assert not bool(sol.solved.all())
    assert bool(torch.isfinite(sol.x).all())


def test_base_class_makes_x_finite_and_flags_error():
    class Broken(QPBackend):
        name = "broken"

        def _solve(self, problem):
            x = torch.full((problem.batch_size, problem.n_vars), float("nan"), dtype=problem.dtype)
            return RawSolution(x=x, status=torch.zeros(problem.batch_size, dtype=torch.long))

    sol = Broken().solve(make_projection(3, 2, 2))
    assert bool(torch.isfinite(sol.x).all())
    assert bool((sol.status == QPStatus.ERROR).all())


# --------------------------------------------------------------------------------------
# The torch backend
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("n,m", [(2, 5), (2, 20), (8, 10), (8, 60)])
def test_torch_float32(n, m):
    p = make_projection(128, n, m, seed=7, inactive=0.25)
    ref = reference().solve(p)
    sol = get_backend("torch").solve(p.to(dtype=torch.float32))
    assert sol.x.dtype == torch.float32 and sol.z.dtype == torch.float32
    assert bool(sol.solved.all())
    assert (sol.x.double() - ref.x).abs().max().item() <= 1e-4


@pytest.mark.parametrize("n", [2, 8])
def test_torch_general_spd_hessian(n):
    p = make_projection(64, n, 12, seed=21, inactive=0.2)
    g = torch.Generator().manual_seed(0)
    R = torch.randn(64, n, n, generator=g, dtype=torch.float64)
    P = R @ R.transpose(1, 2) + 0.5 * torch.eye(n, dtype=torch.float64)
    q = torch.randn(64, n, generator=g, dtype=torch.float64)
    general = QPProblem(P, q, p.G, p.h, p.mask)
    ref = reference().solve(general)
    sol = get_backend("torch").solve(general)
    assert bool(ref.solved.all()) and bool(sol.solved.all())
    assert (sol.x - ref.x).abs().max().item() <= 1e-6
    assert general.dual_residual(sol.x, sol.z).max().item() <= 1e-6


def test_torch_ipm_matches_enumeration_on_n2():
    p = make_projection(128, 2, 15, seed=8, inactive=0.2)
    a = get_backend("torch", method="enumerate").solve(p)
    b = get_backend("torch", method="ipm").solve(p)
    assert bool(a.solved.all()) and bool(b.solved.all())
    assert (a.x - b.x).abs().max().item() <= 1e-8
    with pytest.raises(ValueError, match="n <= 2"):
        get_backend("torch", method="enumerate").solve(make_projection(2, 3, 2))
    with pytest.raises(ValueError, match="method"):
        get_backend("torch", method="simplex")
    with pytest.raises(ValueError, match="ipm_dtype"):
        get_backend("torch", ipm_dtype="float16")


def test_torch_auto_picks_active_set_above_two_variables():
    assert (
        get_backend("torch").solve(make_projection(8, 8, 10, seed=4)).info["method"] == "active-set"
    )
    assert (
        get_backend("torch").solve(make_projection(8, 2, 10, seed=4)).info["method"] == "enumerate"
    )


def test_torch_active_set_matches_enumeration_on_n2():
    p = make_projection(256, 2, 15, seed=18, inactive=0.3)
    a = get_backend("torch", method="enumerate").solve(p)
    b = get_backend("torch", method="active-set").solve(p)
    assert bool(a.solved.all()) and bool(b.solved.all())
    torch.testing.assert_close(b.x, a.x, atol=1e-10, rtol=0)
    torch.testing.assert_close(b.z, a.z, atol=1e-8, rtol=0)


def test_torch_active_set_step_cap_reports_max_iter():
    # a box corner: the projection of (3, ..., 3) onto x <= 1 needs one step per row
    n = 6
    G = torch.eye(n, dtype=torch.float64).expand(5, n, n).contiguous()
    p = QPProblem.projection(
        torch.full((5, n), 3.0, dtype=torch.float64), G, torch.ones(5, n, dtype=torch.float64)
    )
    capped = get_backend("torch", method="active-set", max_iter=3).solve(p)
    assert capped.status.tolist() == [int(QPStatus.MAX_ITER)] * 5
    assert bool(torch.isfinite(capped.x).all())
    assert int((capped.x == 1.0).sum(-1).max()) == 3  # three rows in, exactly on them
    # the capped point is dual feasible: stationarity holds with the returned multipliers
    assert p.dual_residual(capped.x, capped.z).max().item() <= 1e-12
    rnd = make_projection(256, 8, 40, seed=0)  # some are capped while a row is on its way in
    early = get_backend("torch", method="active-set", max_iter=6).solve(rnd)
    assert bool((early.status == int(QPStatus.MAX_ITER)).any())
    assert bool((early.z >= 0).all()) and rnd.dual_residual(early.x, early.z).max().item() <= 1e-9
    full = get_backend("torch", method="active-set").solve(p)
    assert bool(full.solved.all()) and full.info["iterations"].tolist() == [n] * 5
    torch.testing.assert_close(full.x, torch.ones(5, n, dtype=torch.float64))


def test_torch_enumeration_buckets_by_row_count():
    # most problems with a few rows, some with many: the bucketed pass must agree
    # with one padded pass, multipliers included (rows are reordered per bucket)
    p = make_projection(2048, 2, 20, seed=23)
    g = torch.Generator().manual_seed(5)
    count = torch.where(
        torch.rand(2048, generator=g) < 0.85,
        torch.randint(0, 5, (2048,), generator=g),
        torch.randint(0, 21, (2048,), generator=g),
    )
    mask = torch.rand(2048, 20, generator=g).argsort(-1) < count.unsqueeze(-1)
    A = torch.where(mask.unsqueeze(-1), p.G, 0.0)
    b = torch.where(mask, p.h, 1.0)
    y0 = -p.q
    yb, mub, fb = tb.enumerate_projection(y0, A, b)
    yp, mup, fp = tb.enumerate_projection(y0, A, b, bucket=False)
    assert enumeration._bucket_edges(torch.bincount(mask.sum(-1), minlength=21).tolist()) != [20]
    torch.testing.assert_close(yb, yp, atol=1e-12, rtol=0)
    torch.testing.assert_close(mub, mup, atol=1e-10, rtol=0)
    assert bool((fb == fp).all()) and bool(fb.all())


@settings(max_examples=50, deadline=None)
@given(hist=st.lists(st.integers(0, 3000), min_size=1, max_size=40))
def test_bucket_edges_cover_every_row_count(hist):
    edges = enumeration._bucket_edges(hist)
    assert edges == sorted(set(edges)) and all(1 <= e <= len(hist) - 1 for e in edges)
    lo = 0
    covered = set()
    for e in edges:
        covered |= set(range(lo + 1, e + 1))
        lo = e
    assert {c for c, h in enumerate(hist) if h and c > 0} <= covered


def test_torch_enumeration_primal_pass_agrees_with_dual_pass(monkeypatch):
    p = make_projection(128, 2, 14, seed=13, inactive=0.2)
    dual = get_backend("torch").solve(p)
    # A dual pass that finds nothing leaves y0, which is infeasible for most of these
    # problems, so they all go through the full primal check instead.
    monkeypatch.setattr(enumeration, "_dual_chunk", lambda *args: args[5])
    primal = get_backend("torch").solve(p)
    assert bool(dual.solved.all()) and bool(primal.solved.all())
    torch.testing.assert_close(primal.x, dual.x, atol=1e-12, rtol=0)
    torch.testing.assert_close(primal.z, dual.z, atol=1e-10, rtol=0)


def test_torch_chunking_does_not_change_the_answer():
    p = make_projection(64, 2, 25, seed=12, inactive=0.1)
    a = get_backend("torch").solve(p)
    b = get_backend("torch", chunk_elements=64 * 25 * 7).solve(p)  # 7 pairs per chunk
    torch.testing.assert_close(a.x, b.x, atol=0, rtol=0)
    torch.testing.assert_close(a.status, b.status)


@settings(max_examples=60, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    m=st.integers(0, 12),
    slack=st.floats(0.0, 1.0),
    scale=st.floats(0.1, 10.0),
)
def test_torch_enumeration_is_exact(seed, m, slack, scale):
    p = make_projection(1, 2, m, seed=seed, margin=(0.0, slack))
    p = QPProblem.projection(-scale * p.q, p.G, p.h)
    sol = get_backend("torch").solve(p)
    exact = exact_projection_2d(-p.q[0].numpy(), p.G[0].numpy(), p.h[0].numpy())
    assert exact is not None and sol.solved.item()
    np.testing.assert_allclose(sol.x[0].numpy(), exact, atol=1e-8 * (1 + scale))


@pytest.mark.parametrize("method", ["active-set", "ipm"])
@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(3, 10), m=st.integers(1, 40))
def test_torch_general_methods_satisfy_kkt(method, seed, n, m):
    p = make_projection(4, n, m, seed=seed, inactive=0.2)
    sol = get_backend("torch", method=method).solve(p)
    assert bool(sol.solved.all())
    assert sol.primal_residual.max().item() <= 1e-9
    assert p.dual_residual(sol.x, sol.z).max().item() <= 1e-8
    slack = p.h - (p.G @ sol.x.unsqueeze(-1)).squeeze(-1)
    assert (sol.z * slack).abs().where(p.mask, torch.zeros_like(slack)).max().item() <= 1e-8


def test_torch_compile_failure_falls_back_to_eager(monkeypatch):
    def broken_compile(fn, **kwargs):
        def call(*args):
            raise RuntimeError("C++ compile error (simulated)")

        return call

    monkeypatch.setattr(torch, "compile", broken_compile)
    monkeypatch.setattr(tb._KERNELS, "compiled", {})
    monkeypatch.setattr(tb._KERNELS, "failed", {})
    p = make_projection(16, 2, 6, seed=1)
    with pytest.warns(RuntimeWarning, match="running eager"):
        sol = get_backend("torch", compile=True).solve(p)
    eager = get_backend("torch").solve(p)
    torch.testing.assert_close(sol.x, eager.x)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once, then silently eager
        get_backend("torch", compile=True).solve(p)


@pytest.mark.skipif(
    not os.environ.get("SAFE_COVERAGE_TEST_COMPILE"),
    reason="real torch.compile takes ~30 s on 2 cores; set SAFE_COVERAGE_TEST_COMPILE=1",
)
@pytest.mark.parametrize("n,m", [(2, 12), (8, 30)])
def test_torch_compile_matches_eager(n, m):
    p = make_projection(64, n, m, seed=31, inactive=0.2)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # a fallback to eager fails the test
        compiled = get_backend("torch", compile=True).solve(p)
    eager = get_backend("torch").solve(p)
    assert bool(compiled.solved.all())
    assert (compiled.x - eager.x).abs().max().item() <= 1e-10


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n,m", [(2, 20), (8, 60)])
def test_torch_cuda(dtype, n, m):
    p = make_projection(512, n, m, seed=3, inactive=0.2)
    ref = reference().solve(p)
    sol = get_backend("torch").solve(p.to(dtype=dtype, device="cuda"))
    assert sol.x.device.type == "cuda" and sol.x.dtype == dtype
    assert sol.status.device.type == "cuda"
    assert bool(sol.solved.all())
    tol = 1e-6 if dtype == torch.float64 else 1e-4
    assert (sol.x.double().cpu() - ref.x).abs().max().item() <= tol


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), B=st.integers(1, 9), m=st.integers(0, 30))
def test_true_first_is_a_stable_front_compaction(seed, B, m):
    from safe_coverage.shield.qp import true_first

    g = torch.Generator().manual_seed(seed)
    mask = torch.rand(B, m, generator=g) < torch.rand(1, generator=g)
    order = true_first(mask)
    ref = torch.sort((~mask).to(torch.uint8), dim=-1, stable=True).indices
    assert torch.equal(order, ref)


# --- the planar working-set method (n <= 2) ------------------------------------------


@pytest.mark.parametrize("m", [1, 5, 20])
def test_torch_planar_matches_reference(m):
    p = make_projection(512, 2, m, seed=31 + m, inactive=0.2)
    ref = reference().solve(p)
    sol = get_backend("torch", method="planar").solve(p)
    assert bool(ref.solved.all()) and bool(sol.solved.all())
    assert sol.info["method"] == "planar"
    assert (sol.x - ref.x).abs().max().item() <= 1e-9
    # KKT with the returned multipliers: stationarity, dual feasibility, complementarity
    assert p.dual_residual(sol.x, sol.z).max().item() <= 1e-9
    assert bool((sol.z >= 0).all())
    assert p.constraint_violation(sol.x).max().item() <= 1e-9
    enum = get_backend("torch", method="enumerate").solve(p)
    torch.testing.assert_close(sol.x, enum.x, atol=1e-10, rtol=0)


def test_torch_planar_detects_infeasible_problems_like_enumeration():
    g = torch.Generator().manual_seed(3)
    B, m = 2000, 6
    y0 = 3 * torch.randn(B, 2, generator=g, dtype=torch.float64)
    A = torch.randn(B, m, 2, generator=g, dtype=torch.float64)
    b = torch.randn(B, m, generator=g, dtype=torch.float64)  # the origin need not be feasible
    y, mu, status, steps = tb.planar_projection(y0, A, b)
    _, _, feasible = tb.enumerate_projection(y0, A, b)
    solved = status == int(QPStatus.SOLVED)
    assert 0 < int((~feasible).sum()) < B  # both kinds occur
    assert bool((solved == feasible).all())
    assert bool((status[~solved] == int(QPStatus.INFEASIBLE)).all())
    # where solved: feasible, and at least as close to y0 as the reference's answer
    ok = solved.nonzero().squeeze(-1)
    ref = reference().solve(QPProblem.projection(y0[ok], A[ok], b[ok]))
    An = A[ok] / A[ok].norm(dim=-1, keepdim=True)
    bn = b[ok] / A[ok].norm(dim=-1)
    assert ((An @ y[ok].unsqueeze(-1)).squeeze(-1) - bn).max().item() <= 1e-8
    d_ours = ((y[ok] - y0[ok]) ** 2).sum(-1)
    d_ref = ((ref.x - y0[ok]) ** 2).sum(-1)
    assert (d_ours - d_ref).max().item() <= 1e-8 * (1 + d_ref.max().item())


def test_torch_planar_edge_cases_and_step_cap():
    f64 = torch.float64
    # m = 0: the point itself; n = 1: an interval
    y, mu, status, steps = tb.planar_projection(
        torch.ones(3, 2, dtype=f64), torch.zeros(3, 0, 2, dtype=f64), torch.zeros(3, 0, dtype=f64)
    )
    assert (
        y.tolist() == [[1.0, 1.0]] * 3 and status.tolist() == [0] * 3 and steps.tolist() == [0] * 3
    )
    A1 = torch.tensor([[[1.0], [-1.0]]], dtype=f64).expand(4, 2, 1)
    y, _, status, _ = tb.planar_projection(
        torch.tensor([[3.0], [-3.0], [0.5], [1.0]], dtype=f64), A1, torch.ones(4, 2, dtype=f64)
    )
    assert y.squeeze(-1).tolist() == [1.0, -1.0, 0.5, 1.0] and status.tolist() == [0] * 4
    # a zero row with b < 0 can never hold; with b >= 0 it is neutral
    A = torch.tensor([[[0.0, 0.0], [1.0, 0.0]], [[0.0, 0.0], [1.0, 0.0]]], dtype=f64)
    b = torch.tensor([[-1.0, 1.0], [1.0, 1.0]], dtype=f64)
    _, _, status, _ = tb.planar_projection(torch.full((2, 2), 2.0, dtype=f64), A, b)
    assert status.tolist() == [int(QPStatus.INFEASIBLE), int(QPStatus.SOLVED)]
    # a corner needs two steps; capped at one it is reported, not returned as solved
    corner = (
        torch.full((5, 2), 3.0, dtype=f64),
        torch.eye(2, dtype=f64).expand(5, 2, 2),
        torch.ones(5, 2, dtype=f64),
    )
    y, _, status, steps = tb.planar_projection(*corner)
    assert y.tolist() == [[1.0, 1.0]] * 5 and steps.tolist() == [2] * 5
    _, _, status, _ = tb.planar_projection(*corner, max_steps=1)
    assert status.tolist() == [int(QPStatus.MAX_ITER)] * 5
    with pytest.raises(ValueError, match="n <= 2"):
        get_backend("torch", method="planar").solve(make_projection(2, 3, 2))


def test_torch_planar_compiled_step_equals_eager():
    p = make_projection(256, 2, 12, seed=41, inactive=0.2)
    eager = get_backend("torch", method="planar").solve(p)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no compile failure
        compiled = get_backend("torch", method="planar", compile=True).solve(p)
    assert bool(compiled.solved.all())
    torch.testing.assert_close(compiled.x, eager.x, atol=1e-12, rtol=0)


def test_torch_planar_degenerate_vertices_match_reference():
    """Rows through a few shared points at quantised angles: parallel rows, three or
    more rows through one vertex, ties between working sets."""
    g = torch.Generator().manual_seed(9)
    B, m = 1500, 12
    f64 = torch.float64
    pts = 0.5 * torch.randn(B, 3, 2, generator=g, dtype=f64)
    q = pts.gather(1, torch.randint(0, 3, (B, m), generator=g).unsqueeze(-1).expand(B, m, 2))
    ang = torch.randint(0, 8, (B, m), generator=g).to(f64) * (torch.pi / 4)
    A = torch.stack([ang.cos(), ang.sin()], -1)
    b = (A * q).sum(-1) + (torch.rand(B, m, generator=g, dtype=f64) < 0.3).to(f64)
    y0 = 3 * torch.randn(B, 2, generator=g, dtype=f64)
    y, _, status, _ = tb.planar_projection(y0, A, b)
    ref = reference().solve(QPProblem.projection(y0, A, b))
    solved = status == int(QPStatus.SOLVED)
    assert bool((solved == ref.solved).all()) and 0 < int(solved.sum()) < B
    assert (y - ref.x)[solved].abs().max().item() <= 1e-9


# --------------------------------------------------------------------------------------
# native: the dual active set in C
# --------------------------------------------------------------------------------------

native_only = pytest.mark.skipif(
    "native" not in BACKENDS,
    reason=f"native backend unavailable: {unavailable_backends().get('native')}",
)


@native_only
@pytest.mark.parametrize("n,m", [(2, 7), (8, 60), (8, 82), (20, 40)])
def test_native_active_set_equals_the_torch_active_set(n, m):
    """Same method, same steps: the C kernel and the torch lock-step agree to round-off,
    multipliers, status and step counts included."""
    from safe_coverage.shield.backends.native import native_dual_active_set

    p = make_projection(300, n, m, seed=31 + n, inactive=0.2)
    A = torch.where(p.mask.unsqueeze(-1), p.G, 0.0)
    b = torch.where(p.mask, p.h, 1.0)
    y, mu, status, steps = tb.dual_active_set(-p.q, A, b)
    yn, mun, statusn, stepsn = native_dual_active_set(-p.q, A, b)
    assert torch.equal(statusn, status) and bool((status == int(QPStatus.SOLVED)).all())
    torch.testing.assert_close(yn, y, atol=1e-11, rtol=0)
    torch.testing.assert_close(mun, mu, atol=1e-9, rtol=0)
    assert torch.equal(stepsn, steps)
    # threads split the batch; the answer does not depend on how
    y1 = native_dual_active_set(-p.q, A, b, threads=1)[0]
    y3 = native_dual_active_set(-p.q, A, b, threads=3)[0]
    assert torch.equal(y1, y3)


@native_only
def test_native_infeasible_zero_rows_step_cap_and_bad_settings():
    from safe_coverage.shield.backends.native import NMAX, native_dual_active_set

    bad = infeasible_problem(16, 5)
    sol = get_backend("native").solve(bad)
    assert sol.status.tolist() == [int(QPStatus.INFEASIBLE)] * 16 and bool(
        torch.isfinite(sol.x).all()
    )
    # a zero row with b < 0 is infeasible without a step; one with b >= 0 is neutral
    y0 = torch.ones(2, 3, dtype=torch.float64)
    A = torch.zeros(2, 2, 3, dtype=torch.float64)
    A[:, 1, 0] = 1.0
    b = torch.tensor([[-1.0, 0.5], [1.0, 0.5]], dtype=torch.float64)
    y, mu, status, _ = native_dual_active_set(y0, A, b)
    assert status.tolist() == [int(QPStatus.INFEASIBLE), int(QPStatus.SOLVED)]
    assert y[1].tolist() == [0.5, 1.0, 1.0] and mu[1].tolist() == [0.0, 0.5]
    # the step cap: the box corner needs one step per row (as the torch test above)
    n = 6
    G = torch.eye(n, dtype=torch.float64).expand(5, n, n).contiguous()
    box = QPProblem.projection(
        torch.full((5, n), 3.0, dtype=torch.float64), G, torch.ones(5, n, dtype=torch.float64)
    )
    capped = get_backend("native", max_iter=3).solve(box)
    assert capped.status.tolist() == [int(QPStatus.MAX_ITER)] * 5
    assert int((capped.x == 1.0).sum(-1).max()) == 3
    assert box.dual_residual(capped.x, capped.z).max().item() <= 1e-12
    with pytest.raises(ValueError, match="threads"):
        get_backend("native", threads=0)
    with pytest.raises(ValueError, match="at most"):
        get_backend("native").solve(make_projection(2, NMAX + 1, 3))


@native_only
def test_native_general_qp_and_float32_through_the_projection_form():
    g = torch.Generator().manual_seed(9)
    R = torch.randn(64, 5, 5, generator=g, dtype=torch.float64)
    P = R @ R.transpose(1, 2) + 0.5 * torch.eye(5, dtype=torch.float64)
    q = torch.randn(64, 5, generator=g, dtype=torch.float64)
    G = torch.randn(64, 12, 5, generator=g, dtype=torch.float64)
    h = torch.rand(64, 12, generator=g, dtype=torch.float64)  # x = 0 feasible
    p = QPProblem(P, q, G, h)
    want = reference().solve(p)
    got = get_backend("native").solve(p)
    assert bool(got.solved.all())
    torch.testing.assert_close(got.x, want.x, atol=1e-7, rtol=0)
    got32 = get_backend("native").solve(p.to(dtype=torch.float32))
    assert got32.x.dtype == torch.float32
    torch.testing.assert_close(got32.x.double(), want.x, atol=1e-4, rtol=0)


def test_native_without_a_compiler_is_listed_with_the_reason(monkeypatch):
    from safe_coverage.shield.backends import native

    monkeypatch.setattr(native, "_LIB", None)
    monkeypatch.setattr(native, "_ERR", None)
    monkeypatch.setattr(native, "_compiler", lambda: None)
    ok, why = native.native_available()
    assert not ok and "no C compiler" in why


@native_only
@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs os.fork")
def test_native_thread_pool_survives_a_fork():
    """A forked child (e.g. a fork-started worker) must not submit to the parent's
    pool, whose threads it does not have: it would wait forever."""
    from safe_coverage.shield.backends.native import native_dual_active_set

    p = make_projection(512, 8, 20, seed=3)
    A, b = torch.where(p.mask.unsqueeze(-1), p.G, 0.0), torch.where(p.mask, p.h, 1.0)
    want = native_dual_active_set(-p.q, A, b, threads=2)[0]  # the parent's pool exists now
    pid = os.fork()
    if pid == 0:  # child: solve with threads again, exit 0 if it matches
        code = 1
        try:
            # torch's own OpenMP pool does not survive a fork either (a torch op with two
            # threads in the child hangs once the parent ran one): one torch thread here,
            # so what is tested is the native pool alone
            torch.set_num_threads(1)
            got = native_dual_active_set(-p.q, A, b, threads=2)[0]
            code = 0 if torch.equal(got, want) else 2
        finally:
            os._exit(code)
    deadline = __import__("time").monotonic() + 60
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if __import__("time").monotonic() > deadline:
            os.kill(pid, 9)
            pytest.fail("the forked child hung on the native thread pool")
        __import__("time").sleep(0.05)
    assert os.waitstatus_to_exitcode(status) == 0


def test_native_cache_falls_back_to_a_temp_folder(monkeypatch, tmp_path):
    from safe_coverage.shield.backends import native

    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    monkeypatch.setenv("SAFE_COVERAGE_CACHE", str(blocked / "sub"))  # cannot be created
    path = native._cache_dir()
    assert (
        path.is_dir()
        and os.access(path, os.W_OK)
        and str(path).startswith(__import__("tempfile").gettempdir())
    )
    monkeypatch.setenv("SAFE_COVERAGE_CACHE", str(tmp_path / "cache"))
    assert native._cache_dir() == tmp_path / "cache"
