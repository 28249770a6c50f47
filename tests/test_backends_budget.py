"""No backend may hang the shield: iteration caps that are never unbounded, and a wall-clock
budget (`QPBackend.solve(problem, time_limit_s=...)`, `CBFShield(time_limit_s=...)`) after
which the unsolved problems take the certified stop action, flagged."""

from __future__ import annotations

import math
import time
import warnings

import pytest
import torch

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield
from safe_coverage.shield.backends import available_backends, get_backend
from safe_coverage.shield.backends.proxqp_batch import CHUNK_PER_THREAD
from safe_coverage.shield.backends.qpsolvers_backend import DAQPBackend
from safe_coverage.shield.qp import QPProblem, QPStatus

ALL = ["torch", "native", "proxqp-batch", "daqp", "proxqp", "piqp", "osqp", "clarabel"]
#: A problem of the decentralized shield with a policy flying at the nearest obstacle
#: (scenario c): an agent pinned by near-opposite rows with slack ~1e-6 around the stop
#: action. ProxQP runs into its outer cap (1000) after ~16,000 inner iterations on it
#: (~0.3 s idle, ~1 s on a loaded CPU); a step had dozens of such problems.
PINNED_Q = [0.9538388848304749, -4.908176422119141]
PINNED_G = [
    [0.9693072791408178, 0.2458523919034036],
    [-0.2942117077577435, 0.9557402738287594],
    [-0.1308161666780262, 0.9914066423701561],
    [-0.35716762181274175, 0.93404030423137],
    [-0.19704729594352047, 0.9803939836419574],
    [-0.5519021588310519, 0.8339088721662723],
    [-0.9799163774613288, 0.1994088593394652],
    [0.8339088721662722, 0.5519021588310521],
    [0.19940885933946578, 0.9799163774613286],
    [0.8011510291116726, 0.5984622198211913],
    [0.1433226315199262, 0.9896760193589635],
    [-0.5984622198211913, 0.8011510291116727],
]
PINNED_H = [
    1.0309872752699685e-08, 2.6872127804321713e-02, 2.6872249248501661e-02,
    -5.2860022241049028e-06, -5.4032674106084023e-06, 1.8477388754906208e00,
    1.8477497693674250e00, 1.8477520175048634e00, 1.8477398066996378e00,
    1.8477590621748143e00, 1.8477590621748143e00, 1.8477590621748143e00,
]


def _pinned(B: int) -> QPProblem:
    G = torch.tensor(PINNED_G, dtype=torch.float64).expand(B, -1, -1)
    h = torch.tensor(PINNED_H, dtype=torch.float64).expand(B, -1)
    # q = -u_nominal for the projection 0.5 |u|^2 - u_nom' u
    u_nom = -torch.tensor(PINNED_Q, dtype=torch.float64).expand(B, -1)
    return QPProblem.projection(u_nom.contiguous(), G.contiguous(), h.contiguous())


def _need(name: str) -> None:
    if name not in available_backends():
        pytest.skip(f"backend {name!r} not available here")


# --- iteration caps: never unbounded -------------------------------------------------------------
CAPS = [
    ("osqp", "max_iter"), ("piqp", "max_iter"), ("clarabel", "max_iter"), ("daqp", "iter_limit"),
    ("proxqp", "max_iter"), ("proxqp", "max_iter_in"), ("proxqp-batch", "max_iter"),
    ("proxqp-batch", "max_iter_in"), ("torch", "max_iter"), ("native", "max_iter"),
]


@pytest.mark.parametrize(("name", "key"), CAPS)
@pytest.mark.parametrize("bad", [0, -5, math.inf, 2.5, True, "100"])
def test_an_unbounded_or_invalid_iteration_cap_is_refused_naming_it(name, key, bad):
    _need(name)
    with pytest.raises(ValueError, match=rf"{key}=.*integer >= 1.*unbounded work is refused"):
        get_backend(name, **{key: bad})


@pytest.mark.parametrize("name", ["osqp", "piqp", "clarabel", "daqp", "proxqp", "proxqp-batch"])
def test_none_is_no_cap_for_the_native_solvers(name):
    _need(name)
    backend = get_backend(name)
    (key, none_ok), *_ = backend.iteration_caps.items()
    assert not none_ok and isinstance(backend.settings[key], int) and backend.settings[key] >= 1
    with pytest.raises(ValueError, match=key):
        get_backend(name, **{key: None})


@pytest.mark.parametrize("name", ["torch", "native"])
def test_none_is_the_finite_default_cap_of_the_batched_kernels(name):
    _need(name)
    assert get_backend(name, max_iter=None).settings["max_iter"] is None
    assert get_backend(name, max_iter=7).settings["max_iter"] == 7


# --- the budget on a backend call ----------------------------------------------------------------
@pytest.mark.parametrize("bad", [-1.0, math.nan, math.inf, True, "1"])
def test_solve_refuses_a_bad_time_limit(bad):
    with pytest.raises(ValueError, match="time_limit_s"):
        get_backend("torch").solve(_pinned(2), time_limit_s=bad)


@pytest.mark.parametrize("name", ALL)
def test_a_spent_budget_solves_nothing_and_returns_finite_answers(name):
    _need(name)
    t0 = time.perf_counter()
    sol = get_backend(name).solve(_pinned(8), time_limit_s=0)
    assert time.perf_counter() - t0 < 0.5
    assert sol.status.tolist() == [int(QPStatus.TIME_LIMIT)] * 8
    assert bool(torch.isfinite(sol.x).all())


@pytest.mark.parametrize("name", ALL)
def test_a_generous_budget_changes_nothing(name):
    _need(name)
    rng = torch.Generator().manual_seed(0)
    u = torch.randn(16, 2, generator=rng, dtype=torch.float64) * 3
    G = torch.randn(16, 6, 2, generator=rng, dtype=torch.float64)
    h = torch.rand(16, 6, generator=rng, dtype=torch.float64)
    problem = QPProblem.projection(u, G, h)
    free = get_backend(name).solve(problem)
    budgeted = get_backend(name).solve(problem, time_limit_s=60.0)
    assert torch.equal(free.x, budgeted.x) and torch.equal(free.status, budgeted.status)


def test_the_shipped_proxqp_caps_bound_its_inner_iterations_on_a_pinned_problem():
    _need("proxqp")
    from safe_coverage.shield.backends.qpsolvers_backend import PROXQP_SETTINGS, proxqp_dense_qp

    p = _pinned(1)
    P, q, G, h, _ = p.numpy64()
    iters = {}
    for inner in (PROXQP_SETTINGS["max_iter_in"], 1500):  # shipped, ProxQP's own
        qp = proxqp_dense_qp(P[0], q[0], G[0], h[0], {**PROXQP_SETTINGS, "max_iter_in": inner})
        qp.solve()
        iters[inner] = qp.results.info.iter
    # ProxQP's own inner cap lets the pinned problem run ~16,000 inner iterations
    assert iters[1500] > 10_000
    assert iters[PROXQP_SETTINGS["max_iter_in"]] * 2 < iters[1500]
    assert iters[PROXQP_SETTINGS["max_iter_in"]] <= PROXQP_SETTINGS["max_iter"] * PROXQP_SETTINGS["max_iter_in"]


@pytest.mark.parametrize("name", ["proxqp-batch", "proxqp"])
def test_proxqp_on_pinned_problems_stops_at_the_budget(name):
    _need(name)
    # ProxQP's own inner cap: ~16,000 inner iterations per pinned problem (the slow case)
    settings = {"num_threads": 1} if name == "proxqp-batch" else {}
    backend = get_backend(name, max_iter_in=1500, **settings)
    t0 = time.perf_counter()
    one = backend.solve(_pinned(1))
    t_one = time.perf_counter() - t0
    assert one.status.item() == int(QPStatus.MAX_ITER)  # the slow case this guards against
    B = 64  # without a budget: 64 t_one
    budget = 2 * t_one
    t0 = time.perf_counter()
    sol = backend.solve(_pinned(B), time_limit_s=budget)
    elapsed = time.perf_counter() - t0
    # overrun: one problem (the loop) / one chunk (the batch) of capped work, with slack
    per_call = CHUNK_PER_THREAD if name == "proxqp-batch" else 1
    assert elapsed < budget + 2.0 * per_call * t_one + 0.5, (elapsed, t_one)
    late = sol.status == int(QPStatus.TIME_LIMIT)
    assert int(late.sum()) >= B // 2
    assert bool(torch.isfinite(sol.x).all())
    assert sol.info["timed_out"] == int(late.sum())


def test_osqp_gets_the_rest_of_the_budget_as_its_own_time_limit():
    _need("osqp")
    # tolerances OSQP never meets: without its own time limit one problem runs 10^7 iterations
    backend = get_backend("osqp", eps_abs=1e-300, eps_rel=0.0, polishing=False, max_iter=10**7)
    t0 = time.perf_counter()
    sol = backend.solve(_pinned(1), time_limit_s=0.2)
    assert time.perf_counter() - t0 < 2.0
    assert sol.status.tolist() == [int(QPStatus.TIME_LIMIT)]
    assert bool(torch.isfinite(sol.x).all())


# --- the budget in the shield ---------------------------------------------------------------------
class SlowDAQP(DAQPBackend):
    """DAQP taking `delay` seconds per problem (a stand-in for a solver that is slow)."""

    delay = 0.05

    def _solve_one(self, P, q, G, h, time_left):
        time.sleep(self.delay)
        return super()._solve_one(P, q, G, h, time_left)


@pytest.mark.parametrize("bad", [-1, 0, math.nan, math.inf, True, "1"])
def test_the_shield_refuses_a_bad_time_limit(bad):
    env = CoverageEnv(num_envs=1, seed=0)
    with pytest.raises(ValueError, match=r"time_limit_s=.*positive finite number of seconds, or None"):
        CBFShield.for_env(env, time_limit_s=bad)


def _converging(env):
    x = env.reset()["agents", "position"]
    centre = x.mean(-2, keepdim=True)
    return 10.0 * (centre - x), x, torch.zeros_like(x)


@pytest.mark.parametrize("mode", ["decentralized", "joint"])
def test_a_slow_backend_takes_the_certified_stop_action_within_the_budget(mode):
    env = CoverageEnv(scenario="a", num_envs=32, seed=3)
    u, x, v = _converging(env)
    backend = SlowDAQP()
    budget = 0.2
    sh = CBFShield.for_env(env, mode=mode, backend=backend, time_limit_s=budget)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = sh.filter(u, x, v)
        sh.filter(u, x, v)
    n_qp, late = out.info["n_qp"], out.info["qp_timed_out"]
    assert n_qp * SlowDAQP.delay > 4 * budget  # without the budget the step takes longer
    assert out.info["time_qp"] < budget + 3 * SlowDAQP.delay + 0.3
    assert 0 < late < n_qp
    assert sum("time budget" in str(w.message) for w in caught) == 1  # once per shield
    assert bool(torch.isfinite(out.action).all())
    worst, _ = sh.violations(out.action, x, v)
    assert float(worst.max()) <= 1e-9
    stop = -v / env.config.dt
    at_stop = (out.action == stop).all(-1)
    if mode == "decentralized":
        assert int((at_stop & out.info["fallback_agent"]).sum()) >= late
    else:
        assert int((at_stop.all(-1) & out.fallback.squeeze(-1)).sum()) >= late
    # the same step without a budget: every problem solved, none timed out
    free = CBFShield.for_env(env, mode=mode, backend=SlowDAQP(), time_limit_s=None)
    SlowDAQP.delay, delay = 0.0, SlowDAQP.delay
    try:
        ref = free.filter(u, x, v)
    finally:
        SlowDAQP.delay = delay
    assert ref.info["qp_timed_out"] == 0 and ref.info["qp_unsolved"] == 0


def test_a_duck_typed_backend_without_the_keyword_is_still_bounded_between_calls():
    class Plain:
        name = "plain"

        def __init__(self):
            self.inner = get_backend("daqp")
            self.calls = 0

        def solve(self, problem):  # no time_limit_s keyword
            self.calls += 1
            time.sleep(0.3)
            return self.inner.solve(problem)

    env = CoverageEnv(scenario="a", num_envs=8, seed=3)
    u, x, v = _converging(env)
    plain = Plain()
    sh = CBFShield.for_env(env, mode="decentralized", backend=plain, time_limit_s=0.1,
                           generation_rounds=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = sh.filter(u, x, v)
    assert plain.calls == 1  # the first call overran: no further round
    assert bool(torch.isfinite(out.action).all())
    worst, _ = sh.violations(out.action, x, v)
    assert float(worst.max()) <= 1e-9


@pytest.mark.parametrize(("mode", "settings", "interrupted"), [
    ("joint", {}, True),  # eager joint: constraint generation over `solve`
    ("decentralized", {}, True),  # 128 eager problems: enumeration through constraint generation
    ("decentralized", {"method": "planar"}, False),  # the planar steps: fixed caps, not interrupted
])
def test_which_torch_shield_paths_the_budget_interrupts(mode, settings, interrupted):
    """docs/backends.md and docs/shield.md: the torch backend's fixed-step strategies are
    not interrupted by `time_limit_s`; its other paths stop at the budget and fall back
    to the certified stop action, safe."""
    from torchrl.envs import TransformedEnv

    from safe_coverage.envs import make_config

    torch.manual_seed(0)
    env = CoverageEnv(make_config("a"), num_envs=32, seed=0)
    shield = CBFShield.for_env(env, mode=mode, backend="torch", backend_settings=settings,
                               time_limit_s=1e-9, connectivity_edges="mst")
    tenv = TransformedEnv(env, shield)
    td, fallback = tenv.reset(), []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the spent budget's warning
        for _ in range(3):
            td = tenv.step(td.set(("agents", "action"), 2 * torch.randn(32, 4, 2)))["next"]
            fallback.append(td["shield_fallback"].float().mean())
            assert not bool(td["collision"].any()) and bool(td["connected"].all())
    assert (min(fallback) > 0.9) if interrupted else (max(fallback) == 0.0)
