"""Joint mode on the sparse pair structure (`mode="joint", pairs="exact"`): the same safe
action as the dense joint rows to solver tolerance for several backends, the same
certificate verdicts, a safe converging rollout through the `CBFShield` transform, and
refusals that name the alternative."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from test_shield_sparse import CFG, DYN, _converging, _random, _state

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import CBFShield
from safe_coverage.shield import certificate as cert
from safe_coverage.shield.backends import available_backends, get_backend
from safe_coverage.shield.constraints import ConnectivityBuilder, InputBound
from safe_coverage.shield.constraints.neighbours import check_pairs
from safe_coverage.shield.constraints.state import PairList
from safe_coverage.shield.presets import coverage_builders
from safe_coverage.shield.spec import ShieldSpec

BACKENDS = [b for b in ("osqp", "piqp", "clarabel", "daqp", "proxqp") if b in available_backends()]


def _builders():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return coverage_builders(
            CFG, ShieldSpec(mode="joint", connectivity_edges="mst"), obstacles=True
        )


def _shield(pairs: str, n: int, builders, backend="osqp", **kw) -> CBFShield:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Lemma 2's bound, by 3e-4 m/s
        return CBFShield(
            builders, dynamics=DYN, n_agents=n, mode="joint", pairs=pairs, backend=backend, **kw
        )


def _case(nominal: str, B: int, N: int, seed: int):
    spacing = 1.0 if nominal == "crowded" else 2.0
    x, v, obs = _state(B, N, seed=seed, spacing=spacing)
    u = _random(B, N, seed) if nominal == "random" else _converging(x, v)
    return u, x, v, obs


# --- the exact cut: the dense joint answer ---------------------------------------------------
@pytest.mark.parametrize("nominal", ["random", "converging", "crowded"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_joint_exact_cut_gives_the_dense_joint_action(backend: str, nominal: str) -> None:
    N = 32
    u, x, v, obs = _case(nominal, 2, N, seed=N + len(nominal))
    builders = _builders()
    dense = _shield("dense", N, builders, backend).filter(u, x, v, obs)
    sparse_shield = _shield("exact", N, builders, backend)
    sparse = sparse_shield.filter(u, x, v, obs)
    kept = sparse_shield.make_state(x, v, obs).pairs  # the pairs of the step's slots
    assert isinstance(kept, PairList) and kept.n_pairs <= N * (N - 1) // 2
    if nominal != "crowded":  # a crowded team of 32 is within one search radius
        assert kept.n_pairs < N * (N - 1) // 2
    assert torch.equal(dense.fallback, sparse.fallback)
    assert torch.equal(dense.info["unsafe"], sparse.info["unsafe"])
    assert torch.equal(dense.info["pass_through"], sparse.info["pass_through"])
    torch.testing.assert_close(sparse.action, dense.action, rtol=0, atol=1e-6)
    assert bool(dense.intervened.any())  # the rows matter on these states


def test_joint_exact_cut_at_64_agents_torch_and_osqp() -> None:
    """At 64 agents (sparse matrices into OSQP) and on the torch backend (dense solve of the
    kept rows), the converging nominal: the dense joint answer."""
    N = 64
    u, x, v, obs = _case("converging", 1, N, seed=5)
    builders = _builders()
    ref = _shield("dense", N, builders, "daqp").filter(u, x, v, obs)
    for backend in ("osqp", "torch"):
        got = _shield("exact", N, builders, backend).filter(u, x, v, obs)
        assert torch.equal(got.fallback, ref.fallback)
        torch.testing.assert_close(got.action, ref.action, rtol=0, atol=1e-6)


def test_sparse_matrices_give_the_dense_matrices_answer() -> None:
    """The csc path of every sparse-input backend against its dense path, same problems."""
    N = 32
    u, x, v, obs = _case("crowded", 1, N, seed=3)
    builders = _builders()
    for name in [b for b in BACKENDS if get_backend(b).sparse_input]:
        sparse_in, dense_in = get_backend(name), get_backend(name)
        dense_in.sparse_min_vars = math.inf
        assert sparse_in.goes_sparse(2 * N) and not dense_in.goes_sparse(2 * N)
        a = _shield("exact", N, builders, sparse_in).filter(u, x, v, obs)
        b = _shield("exact", N, builders, dense_in).filter(u, x, v, obs)
        torch.testing.assert_close(a.action, b.action, rtol=0, atol=1e-6, msg=name)
    assert not get_backend("osqp").goes_sparse(8)  # the paper's 4 UAVs: dense, as before


# --- the certificate ----------------------------------------------------------------------------
@pytest.mark.parametrize("nominal", ["random", "converging", "crowded"])
def test_joint_certificate_verdicts_agree(nominal: str) -> None:
    """`certify_joint` on the dense state and on the sparse one, for the nominal itself (it
    violates rows) and for half of it: the same step `alpha`, the same verdict."""
    N = 32
    u, x, v, obs = _case(nominal, 4, N, seed=11)
    builders = _builders()
    dense, sparse = _shield("dense", N, builders), _shield("exact", N, builders)
    for cand in (u, 0.5 * u, torch.zeros_like(u)):
        ds = dense.make_state(x, v, obs, nominal=cand)
        ss = sparse.make_state(x, v, obs, nominal=cand)
        assert ss.neighbours is not None and ss.pairs.n_pairs <= ds.pairs.n_pairs
        rd = cert.certify_joint(builders, ds, cand)
        rs = cert.certify_joint(builders, ss, cand)
        assert torch.equal(rd.exact_ok, rs.exact_ok)
        torch.testing.assert_close(rs.alpha, rd.alpha, rtol=0, atol=1e-12)
        torch.testing.assert_close(rs.action, rd.action, rtol=0, atol=1e-12)


def test_joint_search_radius_covers_the_predicted_graph() -> None:
    """The joint search radius holds every pair one step can bring within R_c."""
    builders = _builders()
    conn = next(b for b in builders if isinstance(b, ConnectivityBuilder))
    rho = CFG.v_max / CFG.dt
    r = conn.joint_search_radius(rho, CFG.dt)
    assert r >= conn.comm_radius + 2 * CFG.dt**2 * rho
    u, x, v, obs = _case("random", 1, 32, seed=2)
    state = _shield("exact", 32, builders).make_state(x, v, obs)
    assert state.neighbours.radius >= r


# --- safety through the transform ----------------------------------------------------------
def _connected(x: np.ndarray, radius: float) -> bool:
    d = np.linalg.norm(x[:, None] - x[None], axis=-1)
    adj = d <= radius
    seen, todo = {0}, [0]
    while todo:
        i = todo.pop()
        for j in np.nonzero(adj[i])[0]:
            if j not in seen:
                seen.add(int(j))
                todo.append(int(j))
    return len(seen) == len(x)


def test_converging_rollout_at_64_agents_is_safe() -> None:
    from torchrl.envs import TransformedEnv

    cfg = make_config("swarm64")
    env = CoverageEnv(cfg, num_envs=1, seed=3)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shield = CBFShield.for_env(
            env, mode="joint", pairs="exact", connectivity_edges="mst", backend="osqp"
        )
    assert shield.pairs == "exact"
    tenv = TransformedEnv(env, shield)
    td = tenv.reset()
    intervened = 0
    for _ in range(6):
        x, v = td["agents", "position"], td["agents", "velocity"]
        to_c = x.mean(1, keepdim=True) - x
        u = 4.0 * to_c / to_c.norm(dim=-1, keepdim=True).clamp_min(1e-9) - v / cfg.dt
        td["agents", "action"] = u
        out = tenv.step(td)
        intervened += int(out["agents", "shield_intervened"].sum())
        td = out["next"]
        xn = td["agents", "position"][0].double().numpy()
        vn = td["agents", "velocity"][0].double().numpy()
        d = np.linalg.norm(xn[:, None] - xn[None], axis=-1) + np.eye(len(xn)) * 1e9
        assert d.min() >= 2 * cfg.uav_radius - 1e-9
        assert _connected(xn, cfg.comm_radius)
        assert np.linalg.norm(vn, axis=-1).max() <= cfg.v_max + 1e-9
        assert not bool(td["collision"].any()) and bool(td["connected"].all())
    assert intervened > 0


# --- refusals -----------------------------------------------------------------------------------
def test_joint_sparse_refusals_name_the_alternative() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        critical = coverage_builders(
            CFG, ShieldSpec(mode="joint", connectivity_edges="critical"), obstacles=True
        )
    with pytest.raises(ValueError, match="connectivity_edges='mst'"):
        check_pairs("exact", critical, 32, "joint")
    tangent = [ConnectivityBuilder(6.0, 3.0, edges="mst", linearization="tangent"), InputBound(2.0)]
    with pytest.raises(ValueError, match="pairs='dense'"):
        check_pairs("exact", tangent, 32, "joint")
    with pytest.raises(ValueError, match="pairs='exact'"):
        check_pairs("dense", _builders(), 1024, "joint")
    assert check_pairs("one_step", _builders(), 1024, "joint") == "one_step"
    with pytest.raises(ValueError, match="compile=False"):
        _shield("exact", 32, _builders(), "torch", compile=True)
    u, x, v, obs = _case("random", 1, 32, seed=1)
    with pytest.raises(ValueError, match="pairs='dense'"):
        _shield("exact", 32, _builders()).violations(u, x, v, obs)
