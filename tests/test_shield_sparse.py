"""The sparse pair structure (`pairs="exact"` / `"one_step"`) of the decentralized shield:
the exact cut gives the dense rows' safe action, the one-step cut stays safe, the structure
is O(N k), refused options name the alternative, and nothing raises or turns NaN."""

from __future__ import annotations

import math
import types
import warnings

import numpy as np
import pytest
import torch

from safe_coverage.envs import CoverageConfig, make_config
from safe_coverage.shield import CBFShield
from safe_coverage.shield.constraints import (
    CollisionBuilder,
    ConnectivityBuilder,
    InputBound,
    ObstacleBuilder,
    VelocityLimit,
    spanning_tree_edges,
)
from safe_coverage.shield.constraints import state as state_module
from safe_coverage.shield.constraints.neighbours import (
    CRITICAL_MAX_AGENTS,
    check_pairs,
    near_obstacles,
    radius_search,
    spanning_forest_slots,
)
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.presets import coverage_builders
from safe_coverage.shield.spec import ShieldSpec

F64 = torch.float64
CFG = types.SimpleNamespace(
    uav_radius=0.2,
    comm_radius=6.0,
    near_radius=3.0,
    obstacle_safe_distance=0.5,
    sensing_radius=2.5,
    v_max=1.0,
    u_max=2.0,
    dt=0.5,
    area_size=20.0,
)
DYN = DoubleIntegrator(CFG.dt, CFG.v_max, CFG.u_max)
COLLIDE = 2 * CFG.uav_radius  # the env's collision distance [m]


def _builders(edges: str = "mst", obstacles: bool = True):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        spec = ShieldSpec(mode="decentralized", connectivity_edges=edges)
        return coverage_builders(CFG, spec, obstacles=obstacles)


def _shield(pairs: str, n: int, builders=None) -> CBFShield:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Lemma 2's bound, by 3e-4 m/s
        return CBFShield(
            builders or _builders(), dynamics=DYN, n_agents=n, mode="decentralized", pairs=pairs
        )


def _step(shield: CBFShield, u, x, v, obs):
    """One shield step on plain tensors: the output and the step's `ShieldState`."""
    return shield.filter(u, x, v, obs), shield.make_state(x, v, obs)


def _lattice(B: int, N: int, spacing: float, jitter: float, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    side = math.ceil(math.sqrt(N))
    grid = torch.stack(torch.meshgrid(torch.arange(side), torch.arange(side), indexing="ij"), -1)
    base = grid.reshape(-1, 2)[:N].to(F64) * spacing
    return base + jitter * torch.rand(B, N, 2, generator=g, dtype=F64)


def _state(B: int, N: int, seed: int, spacing: float = 2.0, n_obs: int = 6):
    """A safe, connected start: jittered lattice, random speeds within v_max, obstacles
    away from every agent (absent ones NaN)."""
    g = torch.Generator().manual_seed(seed + 1)
    x = _lattice(B, N, spacing, 0.3 * spacing, seed)
    angle = 2 * math.pi * torch.rand(B, N, generator=g, dtype=F64)
    speed = 0.6 * torch.rand(B, N, generator=g, dtype=F64)
    v = torch.stack((angle.cos(), angle.sin()), -1) * speed.unsqueeze(-1)
    side = math.ceil(math.sqrt(N)) * spacing
    obs = torch.rand(B, n_obs, 2, generator=g, dtype=F64) * side
    xi = x + CFG.dt * v
    far = (xi.unsqueeze(2) - obs.unsqueeze(1)).norm(dim=-1).amin(1) > 1.0
    obs = torch.where(far.unsqueeze(-1), obs, torch.full_like(obs, math.nan))
    return x, v, obs


def _converging(x: torch.Tensor, v: torch.Tensor, scale: float = 4.0) -> torch.Tensor:
    """Every agent at full acceleration towards the team's centre (and against its speed)."""
    to_c = x.mean(1, keepdim=True) - x
    return scale * to_c / to_c.norm(dim=-1, keepdim=True).clamp_min(1e-9) - v / CFG.dt


def _random(B: int, N: int, seed: int, scale: float = 4.0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed + 2)
    return scale * (torch.rand(B, N, 2, generator=g, dtype=F64) - 0.5)


def _dense_and(pairs: str, u, x, v, obs):
    N = x.shape[1]
    builders = _builders()
    dense, _ = _step(_shield("dense", N, builders), u, x, v, obs)
    sparse, state = _step(_shield(pairs, N, builders), u, x, v, obs)
    return dense, sparse, state


# --- the exact cut -------------------------------------------------------------------------
@pytest.mark.parametrize("nominal", ["random", "converging", "crowded"])
@pytest.mark.parametrize("N", [16, 64])
def test_exact_cut_gives_the_dense_safe_action(nominal: str, N: int) -> None:
    B = 4
    spacing = 1.0 if nominal == "crowded" else 2.0
    x, v, obs = _state(B, N, seed=N, spacing=spacing)
    u = _random(B, N, N) if nominal == "random" else _converging(x, v)
    dense, sparse, state = _dense_and("exact", u, x, v, obs)
    assert state.pairs is None
    assert torch.equal(dense.fallback, sparse.fallback)
    torch.testing.assert_close(sparse.action, dense.action, rtol=0, atol=1e-9)
    assert bool(dense.intervened.any())  # the rows matter on these states


def test_exact_cut_at_the_threshold_distance() -> None:
    """A pair exactly at the cut radius (dropped) and just inside it (kept), both agents
    pushed together at their full reach: the dense rows give the same action, and the
    dropped row's half condition holds for the worst admissible action."""
    builders = _builders(obstacles=False)
    collision = next(b for b in builders if isinstance(b, CollisionBuilder))
    rho = CFG.v_max / CFG.dt
    cut = collision.cut_radius(rho, CFG.dt, "exact")
    r = 2 * collision.uav_radius
    # the bound itself: at d = cut, eta h / 2 - 2 dt^2 d rho >= 0 (with the margin's slack)
    h = cut * cut - r * r
    assert 0.5 * collision.eta * h - 2 * CFG.dt**2 * cut * rho >= 0
    assert 0.5 * collision.eta * h - 2 * CFG.dt**2 * cut * rho * (1 + 1e-5) < 0
    for d in (cut * (1 + 1e-12), cut * (1 - 1e-12), cut * 0.9):
        x = torch.tensor([[[0.0, 0.0], [d, 0.0], [d / 2, 4.0]]], dtype=F64)
        v = torch.zeros_like(x)
        u = torch.tensor([[[1e3, 0.0], [-1e3, 0.0], [0.0, -1e3]]], dtype=F64)
        dense, sparse, state = _dense_and("exact", u, x, v, torch.zeros(1, 0, 2, dtype=F64))
        torch.testing.assert_close(sparse.action, dense.action, rtol=0, atol=1e-12)
        assert not bool(sparse.fallback.any())
        kept = bool(state.neighbours.valid[0, 0].any() & (state.slot_dist2[0, 0] <= cut**2).any())
        assert kept == (d <= cut)


def test_exact_cut_radii_from_the_builders_rows() -> None:
    """The documented closed forms, and `one_step <= exact`."""
    rho, dt = CFG.v_max / CFG.dt, CFG.dt
    for eta in (0.2, 0.5, 1.0):
        c = CollisionBuilder(0.2, eta=eta)
        a, r = dt * dt * rho * (1 + 1e-6), 0.4
        exact = (2 * a + math.sqrt(4 * a * a + eta * eta * r * r)) / eta
        assert c.cut_radius(rho, dt, "exact") == pytest.approx(exact, rel=1e-12)
        assert c.cut_radius(rho, dt, "one_step") == pytest.approx(r + 2 * a, rel=1e-12)
        assert c.cut_radius(rho, dt, "one_step") <= c.cut_radius(rho, dt, "exact")
        o = ObstacleBuilder(0.5, eta=eta)
        oe = (a + math.sqrt(a * a + eta * eta * 0.25)) / eta
        assert o.cut_radius(rho, dt, "exact") == pytest.approx(oe, rel=1e-12)
    capped = CollisionBuilder(0.2, neighbour_radius=1.0)
    assert capped.cut_radius(rho, dt, "exact") == 1.0


# --- the one-step cut -------------------------------------------------------------------------
def _rollout(pairs: str, u_fn, x, v, obs, steps: int):
    N = x.shape[1]
    shield = _shield(pairs, N)
    worst_pair, worst_obs, worst_speed, fallbacks = math.inf, math.inf, 0.0, 0
    for k in range(steps):
        out = shield.filter(u_fn(x, v, k), x, v, obs)
        assert torch.isfinite(out.action).all()
        fallbacks += int(out.fallback.sum())
        x, v = x + CFG.dt * v, v + CFG.dt * out.action.to(F64)
        xi = (x + CFG.dt * v).numpy()
        for pos in (x.numpy(), xi):  # the referee: brute force in numpy
            d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1)
            d[:, np.arange(N), np.arange(N)] = np.inf
            worst_pair = min(worst_pair, float(d.min()))
            o = obs.numpy()
            if o.shape[1]:
                do = np.linalg.norm(pos[:, :, None] - o[:, None], axis=-1)
                worst_obs = min(worst_obs, float(np.nanmin(np.where(np.isnan(do), np.inf, do))))
        worst_speed = max(worst_speed, float(v.norm(dim=-1).max()))
    return worst_pair, worst_obs, worst_speed, fallbacks


def test_one_step_cut_stays_safe_on_the_true_next_state() -> None:
    x, v, obs = _state(4, 64, seed=3, spacing=1.0)
    pair, ob, speed, _ = _rollout("one_step", lambda x, v, k: _converging(x, v), x, v, obs, 12)
    assert pair >= COLLIDE
    assert ob >= CFG.obstacle_safe_distance
    assert speed <= CFG.v_max * (1 + 1e-9)


def test_one_step_cut_keeps_fewer_collision_rows() -> None:
    x, v, obs = _state(2, 64, seed=5, spacing=1.0)
    u = _converging(x, v)
    rows = {}
    for pairs in ("exact", "one_step"):
        shield = _shield(pairs, 64)
        state = shield.make_state(x, v, obs)
        collision = next(b for b in shield.constraints if isinstance(b, CollisionBuilder))
        rows[pairs] = int(collision.local_rows(state).mask.sum())
        shield.filter(u, x, v, obs)
    assert 0 < rows["one_step"] < rows["exact"]


def test_referee_n64_converging_exact() -> None:
    """The independent referee (numpy, every pair) on the true next states of a rollout of
    converging nominals: no pair below the collision distance, no obstacle hit, within v_max."""
    x, v, obs = _state(2, 64, seed=11, spacing=1.2)
    pair, ob, speed, _ = _rollout("exact", lambda x, v, k: _converging(x, v), x, v, obs, 15)
    assert pair >= COLLIDE
    assert ob >= CFG.obstacle_safe_distance
    assert speed <= CFG.v_max * (1 + 1e-9)


# --- the structure ---------------------------------------------------------------------------
def test_structure_is_o_nk_without_the_dense_index() -> None:
    N, B = 256, 2
    before = set(state_module._PAIR_CACHE)
    x, v, obs = _state(B, N, seed=7, spacing=2.0)
    out, state = _step(_shield("exact", N), _random(B, N, 7), x, v, obs)
    assert set(state_module._PAIR_CACHE) == before  # no dense PairIndex was built
    assert state.pairs is None
    nb = state.neighbours
    k = nb.k
    assert nb.other.shape == (B, N, k) and nb.diff.shape == (B, N, k, 2) and k <= 40
    # exactly the pairs within the search radius (brute force), each once per direction
    xi = state.xi
    d2 = (xi.unsqueeze(2) - xi.unsqueeze(1)).square().sum(-1)
    within = (d2 <= nb.radius**2) & ~torch.eye(N, dtype=torch.bool)
    assert torch.equal(nb.valid.sum(-1), within.sum(-1))
    assert bool(within.gather(2, nb.other)[nb.valid].all())
    assert torch.isfinite(out.action).all()


def test_grid_search_matches_brute_force() -> None:
    g = torch.Generator().manual_seed(0)
    xi = torch.rand(3, 300, 2, generator=g, dtype=F64) * 40.0  # N > GRID_MIN_AGENTS: the grid
    other, valid, diff, dist2 = radius_search(xi, 3.0)
    d2 = (xi.unsqueeze(2) - xi.unsqueeze(1)).square().sum(-1)
    within = (d2 <= 9.0) & ~torch.eye(300, dtype=torch.bool)
    assert torch.equal(valid.sum(-1), within.sum(-1))
    assert bool(within.gather(2, other)[valid].all())
    assert torch.isfinite(diff).all() and bool((dist2[valid] <= 9.0).all())


def test_obstacle_grid_matches_brute_force() -> None:
    """Many agents and obstacles (the grid), some absent, some far outside the team's cells:
    the near obstacles of every agent, in index order, as the brute-force distances give."""
    g = torch.Generator().manual_seed(2)
    xi = torch.rand(2, 400, 2, generator=g, dtype=F64) * 60.0
    obs = torch.rand(2, 500, 2, generator=g, dtype=F64) * 120.0 - 30.0
    obs[0, :20] = math.nan
    obs[1, 3] = torch.tensor([1e9, -1e9], dtype=F64)
    index, valid = near_obstacles(xi, obs, 2.5)
    d2 = (xi.unsqueeze(2) - obs.nan_to_num(1e12).unsqueeze(1)).square().sum(-1)
    within = d2 <= 2.5**2
    assert torch.equal(valid.sum(-1), within.sum(-1))
    assert bool(within.gather(2, index)[valid].all())
    assert bool((index[..., 1:] > index[..., :-1])[valid[..., 1:]].all())  # increasing


def test_spanning_forest_on_slots_equals_the_dense_tree() -> None:
    g = torch.Generator().manual_seed(1)
    xi = torch.rand(6, 60, 2, generator=g, dtype=F64) * 25.0  # several components
    other, valid, _, dist2 = radius_search(xi, 6.0)
    forest = spanning_forest_slots(other, valid, dist2)
    dense = spanning_tree_edges((xi.unsqueeze(2) - xi.unsqueeze(1)).square().sum(-1), 6.0)
    got = torch.zeros_like(dense)
    b = torch.arange(6).view(6, 1, 1).expand_as(other)
    a = torch.arange(60).view(1, 60, 1).expand_as(other)
    got[b[forest], a[forest], other[forest]] = True
    assert torch.equal(got, dense)


# --- refusals, fallback ----------------------------------------------------------------------
def test_refusals_name_the_alternative() -> None:
    critical = _builders("critical")
    with pytest.raises(ValueError, match="connectivity_edges='mst'"):
        check_pairs("exact", critical, 32, "decentralized")
    with pytest.raises(ValueError, match="connectivity_edges='mst'"):
        check_pairs("auto", critical, CRITICAL_MAX_AGENTS + 1, "decentralized")
    assert check_pairs("auto", critical, CRITICAL_MAX_AGENTS, "decentralized") == "dense"
    assert check_pairs("auto", _builders(), 65, "decentralized") == "exact"
    assert check_pairs("auto", _builders(), 65, "joint") == "dense"
    assert check_pairs("exact", _builders(), 32, "joint") == "exact"  # joint: the kept pairs
    with pytest.raises(ValueError, match="pairs='exact'"):
        check_pairs("dense", _builders(), 1024, "decentralized")
    with pytest.raises(ValueError, match="VelocityLimit or InputBound"):
        check_pairs("exact", [CollisionBuilder(0.2)], 32, "decentralized")
    tangent = [ConnectivityBuilder(6.0, 3.0, edges="mst", linearization="tangent"), InputBound(2.0)]
    with pytest.raises(ValueError, match="no sparse form"):
        check_pairs("exact", tangent, 32, "decentralized")
    with pytest.raises(ValueError, match="accepted values"):
        ShieldSpec(pairs="sparse")
    assert ShieldSpec().kwargs()["pairs"] == "auto"
    assert ShieldSpec(pairs="exact").kwargs()["pairs"] == "exact"


def test_cbfshield_takes_the_pairs_keyword() -> None:
    """`CBFShield(pairs=...)`, `for_env` and `from_spec` resolve the rule; a sparse shield
    holds no dense index, refuses `compile=True` and the joint `violations()` in one line,
    and its `build_qp` holds the kept pairs' rows."""
    before = set(state_module._PAIR_CACHE)
    sparse = _shield("exact", 80)
    assert sparse.pairs == "exact" and not any(
        n.startswith("_pairs_") for n, _ in sparse.named_buffers()
    )
    assert _shield("auto", 80).pairs == "exact" and _shield("auto", 64).pairs == "dense"
    assert set(state_module._PAIR_CACHE) == before
    paper, swarm = CoverageConfig(), make_config("swarm256")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert (
            CBFShield.for_env(
                paper, mode="decentralized", pairs="one_step", connectivity_edges="mst"
            ).pairs
            == "one_step"
        )
        assert CBFShield.for_env(paper, mode="decentralized").pairs == "dense"
        assert (
            CBFShield.for_env(swarm, mode="decentralized", connectivity_edges="mst").pairs
            == "exact"
        )
        spec = ShieldSpec(mode="decentralized", pairs="exact", connectivity_edges="mst")
        assert CBFShield.from_spec(paper, spec).pairs == "exact"
        with pytest.raises(ValueError, match="compile=False"):
            CBFShield.for_env(
                paper, mode="decentralized", pairs="exact", compile=True, connectivity_edges="mst"
            )
        assert (
            CBFShield.for_env(paper, mode="joint", pairs="exact", connectivity_edges="mst").pairs
            == "exact"
        )
    x, v, obs = _state(2, 80, seed=19, spacing=1.5)
    u = _converging(x, v)
    with pytest.raises(ValueError, match="pairs='dense'"):
        sparse.violations(u, x, v, obs)
    qp = sparse.build_qp(u, x, v, obs)
    assert qp.G.shape[:2] == (2 * 80, qp.h.shape[1]) and qp.G.shape[-1] == 2
    assert torch.isfinite(qp.G).all()


def test_non_finite_and_unsafe_inputs_fall_back_without_nan() -> None:
    B, N = 3, 32
    x, v, obs = _state(B, N, seed=13, spacing=2.0)
    u = _random(B, N, 13, scale=40.0)
    u[0, 3] = math.nan
    u[1, 5, 0] = math.inf
    x[2, 0] = x[2, 1]  # env 2 is unsafe: two agents on top of each other
    x[1, 7] = math.nan  # env 1's state is not finite
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        out = _shield("exact", N).filter(u, x, v, obs)
    assert torch.isfinite(out.action).all() and torch.isfinite(out.correction).all()
    assert bool(out.fallback.all())
    stop = -v / CFG.dt  # decentralized: the agents of the unsafe pair stop
    torch.testing.assert_close(out.action[2, :2], stop[2, :2])


def test_builders_without_the_velocity_limit_use_the_input_bound() -> None:
    builders = [CollisionBuilder(0.2, neighbour_radius=6.0), InputBound(2.0), VelocityLimit(1.0)]
    x, v, obs = _state(2, 24, seed=17, spacing=1.0, n_obs=0)
    u = _converging(x, v)
    dense = _shield("dense", 24, builders).filter(u, x, v, obs)
    for only in ([builders[0], builders[1]], builders):
        sparse = _shield("exact", 24, only).filter(u, x, v, obs)
        assert torch.isfinite(sparse.action).all()
    torch.testing.assert_close(sparse.action, dense.action, rtol=0, atol=1e-9)
