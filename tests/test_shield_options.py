"""The shield's performance options: the conservative connectivity linearisation, the
pair-based critical-edge computation, and ``compile=True``.

The conservative chord fan must stay an *inner* approximation of the exact connectivity
disc (so the certificate rarely acts), keep every executed action exactly safe, and
lower the fallback rate against the paper's tangent rows on a fixed set of seeds.
``compile=True`` must return the eager outputs.
"""

from __future__ import annotations

import copy
import math
import pickle
import warnings

import pytest
import torch
from test_shield import (
    DT,
    DYN,
    RC,
    REPS,
    D,
    adversarial,
    exact_violation,
    paper_builders,
    predicted_graph_connected,
    safe_states,
)

from safe_coverage.shield import CBFShield, ConnectivityBuilder, ShieldState
from safe_coverage.shield.backends import available_backends
from safe_coverage.shield.backends.native_strategy import NativeCompact
from safe_coverage.shield.backends.torch_strategies import ActiveSetInGraph, PlanarStrategy
from safe_coverage.shield.constraints import (
    critical_edges,
    critical_pairs,
    graph_connected,
    spanning_tree_edges,
)
from safe_coverage.shield.constraints._polygon import chord_fan


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_shield(mode: str, linearization: str = "conservative", n: int = 4, **kw) -> CBFShield:
    builders = paper_builders()
    builders[1] = ConnectivityBuilder(RC, REPS, linearization=linearization)
    kw.setdefault("backend", "torch")
    return CBFShield(builders, dynamics=DYN, n_agents=n, mode=mode, **kw)


# ----------------------------------------------------------------------------- the chord fan
@pytest.mark.parametrize("chords", [1, 2, 3])
def test_chord_fan_is_inner_and_admits_the_stop_action(chords):
    g = torch.Generator().manual_seed(chords)
    n_cases = 64
    radius = 1.0 + 5.0 * torch.rand(n_cases, generator=g, dtype=D)
    dist = radius * torch.rand(n_cases, generator=g, dtype=D).sqrt()  # z = 0 inside
    th = 2 * math.pi * torch.rand(n_cases, generator=g, dtype=D)
    axis = torch.stack([th.cos(), th.sin()], -1) * 3.0
    reach = 0.05 + 2.0 * torch.rand(n_cases, generator=g, dtype=D)
    normals, slack = chord_fan(axis, dist, radius, reach, chords)
    assert normals.shape == (n_cases, 2 * chords, 2)
    assert torch.allclose(normals.norm(dim=-1), torch.ones(1, dtype=D))
    assert (slack >= -1e-9 * radius.unsqueeze(-1)).all()  # z = 0 satisfies every row
    # sample the reach ball: every point the rows admit lies in the disc
    z = torch.rand(n_cases, 4000, 2, generator=g, dtype=D) * 2 - 1
    z = z[..., :] * reach.view(-1, 1, 1)
    inside_ball = z.norm(dim=-1) <= reach.unsqueeze(-1)
    admitted = (torch.einsum("crk,csk->csr", normals, z) <= slack.unsqueeze(1)).all(-1)
    centre = -dist.unsqueeze(-1) * axis / axis.norm(dim=-1, keepdim=True)
    in_disc = (z - centre.unsqueeze(1)).norm(dim=-1) <= radius.unsqueeze(-1) * (1 + 1e-12)
    assert not (admitted & inside_ball & ~in_disc).any()
    # and it is a good approximation: most of the disc inside the ball is kept
    kept = (admitted & inside_ball & in_disc).sum() / (inside_ball & in_disc).sum()
    assert kept > 0.9


def test_chord_fan_without_reach_is_the_inscribed_polygon():
    axis = torch.tensor([[1.0, 0.0]], dtype=D)
    normals, slack = chord_fan(
        axis, torch.tensor([2.0], dtype=D), torch.tensor([3.0], dtype=D), math.inf, 2
    )
    # a square inscribed in the circle, one vertex towards z = 0: its inradius is r cos(pi/4)
    centre_values = slack + 2.0 * normals[..., 0]  # n . (0 - c) added back: n . c = -2 n_x
    assert torch.allclose(
        centre_values, torch.full_like(slack, 3.0 * math.cos(math.pi / 4)), atol=1e-6
    )


def test_conservative_rows_inner_on_random_states():
    # every QP-feasible point of the conservative rows satisfies the exact connectivity
    # condition (joint pair discs and decentralized midpoint discs)
    g = torch.Generator().manual_seed(0)
    x, v, obs = safe_states(g, 96, 4, 0, 1.0)
    for mode in ("joint", "decentralized"):
        sh = make_shield(mode)
        u = adversarial(g, x, v, obs, "random")
        prob = sh.build_qp(u, x, v, obs)
        n = 8 if mode == "joint" else 2
        # random points of the QP's feasible set: rejection-sample around the stop action
        state = sh.make_state(x, v, obs)
        stop = state.u_stop.reshape(prob.batch_size, n)
        cand = (
            stop.unsqueeze(1)
            + (torch.rand(prob.batch_size, 400, n, generator=g, dtype=D) * 2 - 1) * 2.0
        )
        feas = (
            (torch.einsum("qmn,qsn->qsm", prob.G, cand) <= prob.h.unsqueeze(1))
            | ~prob.mask.unsqueeze(1)
        ).all(-1)
        assert feas.float().mean() > 0.01
        conn = sh.constraints[1]
        if mode == "joint":
            u_pts = cand.reshape(prob.batch_size, -1, 4, 2).transpose(0, 1)  # [S, B, N, 2]
            m = torch.stack(
                [conn.margin(state, up).reshape(prob.batch_size, -1).amin(-1) for up in u_pts], 1
            )
            assert (m[feas] >= -1e-9).all()
        else:
            B = x.shape[0]
            u_pts = cand.reshape(B, 4, -1, 2).permute(2, 0, 1, 3)  # [S, B, N, 2]
            m = torch.stack(
                [conn.local_margin(state, up).amin(-1) for up in u_pts], -1
            )  # [B, N, S]
            assert (m.reshape(B * 4, -1)[feas] >= -1e-9).all()


# ----------------------------------------------------------------------------- the shield
SEEDS = [0, 1, 2, 3]


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_conservative_is_exactly_safe_and_rarely_falls_back(mode):
    fallback = {}
    correction = {}
    for lin in ("tangent", "conservative"):
        sh = make_shield(mode, lin)
        fb, corr = [], []
        for seed in SEEDS:
            g = torch.Generator().manual_seed(seed)
            x, v, obs = safe_states(g, 128, 4, 2, 1.0)
            u = adversarial(g, x, v, obs, "random")
            with warnings.catch_warnings():
                warnings.simplefilter("error")  # a safe state is never reported unsafe
                out = sh.filter(u, x, v, obs)
            viol = exact_violation(list(sh.constraints), x, v, obs, out.action)
            assert viol.max().item() <= 1e-9, (lin, mode, seed)
            if mode == "joint":
                assert predicted_graph_connected(x, v, out.action).all()
            fb.append(out.fallback.float().mean())
            corr.append(out.correction.mean())
        fallback[lin] = torch.stack(fb).mean().item()
        correction[lin] = torch.stack(corr).mean().item()
    assert fallback["tangent"] > 0.2  # the paper's rows: the certificate acts often
    assert fallback["conservative"] < 0.25 * fallback["tangent"]
    assert fallback["conservative"] <= 0.05
    assert correction["conservative"] <= correction["tangent"] * 1.02


def test_for_env_options_reach_the_builder():
    from safe_coverage.envs import CoverageEnv

    base = CoverageEnv(scenario="a", num_envs=2)
    sh = CBFShield.for_env(base, connectivity_linearization="tangent", connectivity_chords=3)
    conn = [c for c in sh.constraints if isinstance(c, ConnectivityBuilder)][0]
    assert conn.linearization == "tangent" and conn.chords == 3
    assert CBFShield.for_env(base).constraints[1].linearization == "conservative"
    with pytest.raises(ValueError, match="linearization"):
        ConnectivityBuilder(RC, REPS, linearization="secant")
    with pytest.raises(ValueError, match="chords"):
        ConnectivityBuilder(RC, REPS, chords=0)


def test_critical_pairs_match_critical_edges():
    g = torch.Generator().manual_seed(3)
    for n in (2, 3, 4, 6):
        xi = torch.rand(256, n, 2, generator=g, dtype=D) * 12.0
        s = ShieldState(xi, torch.zeros_like(xi), xi.new_zeros(256, 0, 2), DYN)
        for rule in (True, False):
            crit_m, kept_m = critical_edges(s.dist2, RC, REPS, triangle_rule=rule)
            crit, kept = critical_pairs(
                s.pair_dist2, s.pairs.third_ik, s.pairs.third_jk, RC, REPS, triangle_rule=rule
            )
            assert torch.equal(crit, crit_m[:, s.pairs.i, s.pairs.j])
            assert torch.equal(kept, kept_m[:, s.pairs.i, s.pairs.j])


def test_reach_is_the_tightest_bound():
    g = torch.Generator().manual_seed(4)
    x, v, obs = safe_states(g, 16, 3, 0, 1.0)
    sh = make_shield("joint", n=3)
    st = sh.make_state(x, v, obs)
    # the speed polygon bounds ||u - u_stop|| by v_max / dt; the acceleration polygon by
    # r + ||u_stop||; the shield passes the smaller one
    inp = 2.0 + (v / DT).norm(dim=-1)
    assert torch.allclose(st.reach, torch.clamp(inp, max=1.0 / DT))


# ----------------------------------------------------------------------------- compile
@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_compiled_equals_eager(mode):
    g = torch.Generator().manual_seed(6)
    x, v, obs = safe_states(g, 24, 4, 2, 1.0)
    eager = make_shield(mode)
    compiled = make_shield(mode, compile=True)
    for kind in ("random", "collide"):
        u = adversarial(g, x, v, obs, kind)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # no compile failure, no unsafe state
            out_c = compiled.filter(u, x, v, obs)
        out_e = eager.filter(u, x, v, obs)
        assert torch.allclose(out_c.action, out_e.action, rtol=0, atol=1e-12)
        assert torch.allclose(out_c.correction, out_e.correction, rtol=0, atol=1e-12)
        assert torch.equal(out_c.fallback, out_e.fallback)
        assert torch.equal(out_c.intervened, out_e.intervened)
        assert torch.equal(out_c.info["pass_through"], out_e.info["pass_through"])
    # decentralized: one graph certifies too; "finish" only compiles if a solve continued
    stages = {"prepare", "finish"} if mode == "decentralized" else {"prepare"}
    assert not compiled._compiler.failed and "prepare" in compiled._compiler.compiled
    assert set(compiled._compiler.compiled) <= stages
    assert compiled.backend.settings["compile"]  # the torch backend's kernels too
    assert not make_shield(
        mode, compile=True, backend_settings={"compile": False}
    ).backend.settings["compile"]
    # a compiled shield pickles and deep-copies (ParallelEnv workers): recompiled lazily
    assert copy.deepcopy(compiled)._compiler.compiled == {}
    assert pickle.loads(pickle.dumps(compiled))._compiler.compiled == {}


def uses_planar(shield, n_problems: int) -> bool:
    """The shield solves a step of ``n_problems`` by the torch backend's planar strategy."""
    return isinstance(shield._strategy_for(n_problems), PlanarStrategy)


@pytest.mark.parametrize("compile_, graph_steps", [(False, None), (True, None), (True, 1)])
def test_decentralized_planar_path_equals_the_backend_path(compile_, graph_steps):
    """decentralized + torch solves with the planar method inside the shield (compiled:
    its first steps and the certificate in the build graph; with one step in the graph
    most solves continue outside and a second graph certifies); the backend path
    (enumeration) gives the same."""
    g = torch.Generator().manual_seed(12)
    x, v, obs = safe_states(g, 48, 4, 2, 1.0)
    # eager, "auto" runs planar from 1024 problems on: force it for this small batch
    settings = None if compile_ else {"method": "planar"}
    planar = make_shield("decentralized", compile=compile_, backend_settings=settings)
    if graph_steps is not None:
        planar._strategy.graph_steps = graph_steps
    ref = make_shield("decentralized", backend_settings={"method": "enumerate"})
    assert uses_planar(planar, 48 * 4) and not uses_planar(ref, 1 << 20)
    auto = make_shield("decentralized")
    assert not uses_planar(auto, 1023) and uses_planar(auto, 1024)
    assert not uses_planar(make_shield("joint"), 1 << 20)
    continued = total = 0
    for kind in ("random", "collide", "scatter", "obstacle", "huge"):
        u = adversarial(g, x, v, obs, kind)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            out = planar.filter(u, x, v, obs)
        want = ref.filter(u, x, v, obs)
        assert out.info["n_qp"] == want.info["n_qp"] > 0
        assert out.info["qp_unsolved"] == 0
        continued += out.info["qp_continued"]
        total += out.info["n_qp"]
        if kind == "huge":
            # a nominal 1e6 away: both answers carry its rounding, and enumeration's
            # tolerance (relative to |nominal|) can leave a 1e-9 miss that the
            # certificate pulls back; planar's tolerance scales with the feasible set
            torch.testing.assert_close(out.action, want.action, atol=1e-8, rtol=0)
            assert bool((out.fallback <= want.fallback).all())
            continue
        torch.testing.assert_close(out.action, want.action, atol=1e-10, rtol=0)
        assert torch.equal(out.fallback, want.fallback)
        assert torch.equal(out.intervened, want.intervened)
    if graph_steps == 1:  # the continuation and the second graph ran
        assert 0 < continued <= total and "finish" in planar._compiler.compiled
    elif compile_:  # most problems end within the graph's steps
        assert continued < 0.5 * total
    else:  # eager: every problem is stepped outside
        assert continued == total


def same_joint_actions(shield, ref, g, x, v, obs, also=None) -> tuple[int, int]:
    """Filter the four adversarial nominal kinds with ``shield`` (no warning allowed) and
    ``ref``: equal actions (1e-10), fallbacks and interventions, every QP solved; ``also``
    ``(shield, atol)``: a second reference for the actions. Returns
    ``(problems continued outside a graph, problems solved)``."""
    continued = total = 0
    for kind in ("random", "collide", "scatter", "obstacle"):
        u = adversarial(g, x, v, obs, kind)
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)
            out = shield.filter(u, x, v, obs)
        want = ref.filter(u, x, v, obs)
        assert out.info["qp_unsolved"] == 0
        continued += out.info.get("qp_continued", 0)
        total += out.info["n_qp"]
        torch.testing.assert_close(out.action, want.action, atol=1e-10, rtol=0)
        if also is not None:
            other, atol = also
            torch.testing.assert_close(
                out.action, other.filter(u, x, v, obs).action, atol=atol, rtol=0
            )
        assert torch.equal(out.fallback, want.fallback)
        assert torch.equal(out.intervened, want.intervened)
    return continued, total


@pytest.mark.parametrize("graph_steps", [None, 2])
def test_joint_compiled_active_set_in_the_graph_equals_eager(graph_steps):
    """joint + torch + compile: the first active-set steps run inside the build graph on
    every problem; the problems they leave are re-solved outside (forced with 2 steps)."""
    g = torch.Generator().manual_seed(16)
    x, v, obs = safe_states(g, 32, 4, 2, 1.0)
    eager = make_shield("joint")
    fused = make_shield("joint", compile=True)
    assert isinstance(fused._strategy, ActiveSetInGraph)
    assert not isinstance(eager._strategy, ActiveSetInGraph)
    ipm = make_shield("joint", compile=True, backend_settings={"method": "ipm"})
    assert not isinstance(ipm._strategy, ActiveSetInGraph)
    if graph_steps is not None:
        fused._strategy.graph_steps = (graph_steps, graph_steps)
    continued, total = same_joint_actions(fused, eager, g, x, v, obs)
    assert total > 0
    if graph_steps is None:
        assert continued < 0.1 * total
    else:
        assert continued > 0.5 * total


def test_compiled_decentralized_redoes_the_certificate_when_an_agent_fails():
    """The fused graph certifies without the line search; with the tangent rows many
    agents fail their exact check, and the line search must then run (second graph)."""
    g = torch.Generator().manual_seed(21)
    x, v, obs = safe_states(g, 32, 4, 2, 1.0)
    eager = make_shield("decentralized", "tangent", backend_settings={"method": "planar"})
    fused = make_shield("decentralized", "tangent", compile=True)
    u = adversarial(g, x, v, obs, "scatter")
    out, want = fused.filter(u, x, v, obs), eager.filter(u, x, v, obs)
    assert bool(want.info["fallback_agent"].any())  # some agent was pulled back
    assert "finish" in fused._compiler.compiled  # ... so the graph's certificate was redone
    torch.testing.assert_close(out.action, want.action, atol=1e-12, rtol=0)
    torch.testing.assert_close(out.info["alpha"], want.info["alpha"], atol=1e-12, rtol=0)
    assert torch.equal(out.fallback, want.fallback)


def test_compile_failure_falls_back_to_eager(monkeypatch):
    g = torch.Generator().manual_seed(7)
    x, v, obs = safe_states(g, 8, 3, 0, 1.0)
    u = adversarial(g, x, v, obs, "random")
    sh = make_shield("decentralized", n=3, compile=True)

    def broken(fn, **kwargs):
        def call(*args):
            raise RuntimeError("C++ compile error (simulated)")

        return call

    monkeypatch.setattr(torch, "compile", broken)
    with pytest.warns(RuntimeWarning, match="torch.compile of the 'prepare' stage failed"):
        out = sh.filter(u, x, v, obs)
    ref = make_shield("decentralized", n=3).filter(u, x, v, obs)
    # the eager fallback runs the planar steps, the small eager reference enumeration
    torch.testing.assert_close(out.action, ref.action, atol=1e-12, rtol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once per stage and shield
        sh.filter(u, x, v, obs)


# ------------------------------------------------------------------ spanning-tree edges
def _brute_force_mst_weight(d: torch.Tensor, radius: float) -> float:
    """Smallest total length of N - 1 edges (within radius) that connect the graph."""
    import itertools

    n = d.shape[0]
    edges = [(i, j) for i in range(n) for j in range(i + 1, n) if d[i, j] <= radius]
    best = math.inf
    for sub in itertools.combinations(edges, n - 1):
        adj = torch.zeros(1, n, n, dtype=torch.bool)
        for i, j in sub:
            adj[0, i, j] = adj[0, j, i] = True
        if graph_connected(adj).item():
            best = min(best, sum(d[i, j].item() for i, j in sub))
    return best


def test_spanning_tree_edges_is_a_minimum_spanning_forest():
    g = torch.Generator().manual_seed(5)
    for n in (2, 3, 4, 5):
        xi = torch.rand(64, n, 2, generator=g, dtype=D) * 14.0
        d = torch.cdist(xi, xi)
        tree = spanning_tree_edges(d.square(), RC)
        assert torch.equal(tree, tree.transpose(-1, -2))
        assert not tree.diagonal(dim1=-2, dim2=-1).any()
        assert not (tree & (d > RC)).any()  # only communication edges
        graph = d <= RC
        # the forest has the graph's components: same reachability, N - c edges
        reach_g = (
            torch.linalg.matrix_power((graph | torch.eye(n, dtype=torch.bool)).double(), n) > 0
        )
        eye = torch.eye(n, dtype=torch.bool)
        reach_t = torch.linalg.matrix_power((tree | eye).double(), n) > 0
        assert torch.equal(reach_g, reach_t)
        components = torch.tensor([len({tuple(row.tolist()) for row in r}) for r in reach_g])
        assert torch.equal(tree.sum((-1, -2)) // 2, n - components)
        for b in range(64):
            if components[b] == 1:
                w = (d[b] * tree[b]).sum().item() / 2
                assert w == pytest.approx(_brute_force_mst_weight(d[b], RC), abs=1e-9)


@pytest.mark.parametrize("mode", ["joint", "decentralized"])
def test_mst_edges_are_exactly_safe_and_keep_the_team_connected(mode):
    builders = paper_builders()
    builders[1] = ConnectivityBuilder(RC, REPS, edges="mst")
    sh = CBFShield(builders, dynamics=DYN, n_agents=4, mode=mode, backend="torch")
    for seed in SEEDS:
        g = torch.Generator().manual_seed(seed)
        x, v, obs = safe_states(g, 128, 4, 2, 1.0)
        for kind in ("random", "collide"):
            u = adversarial(g, x, v, obs, kind)
            with warnings.catch_warnings():
                warnings.simplefilter("error")
                out = sh.filter(u, x, v, obs)
            assert exact_violation(list(sh.constraints), x, v, obs, out.action).max() <= 1e-9
            # the kept edges span every component: in both modes the team stays connected
            assert predicted_graph_connected(x, v, out.action).all(), (mode, seed, kind)
    with pytest.raises(ValueError, match="mst"):
        ConnectivityBuilder(RC, REPS, edges="tree")


def test_mst_edges_let_two_pairs_split_where_critical_edges_lock():
    """Two pairs 5.5 m apart: Definition 1 makes every cross edge critical (no common near
    neighbour), so the far ones can never break; the spanning tree keeps one cross edge."""
    xi = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [5.5, 0.0], [6.0, 0.0]]], dtype=D)
    s = ShieldState(xi, torch.zeros_like(xi), xi.new_zeros(1, 0, 2), DYN)
    b_crit, b_mst = ConnectivityBuilder(RC, REPS), ConnectivityBuilder(RC, REPS, edges="mst")
    crit, mst = b_crit.active(s), b_mst.active(s)
    pairs = list(zip(s.pairs.i.tolist(), s.pairs.j.tolist()))
    kept_crit = {p for p, a in zip(pairs, crit[0].tolist()) if a}
    kept_mst = {p for p, a in zip(pairs, mst[0].tolist()) if a}
    assert kept_crit == {(0, 2), (0, 3), (1, 2), (1, 3)}
    assert kept_mst == {(0, 1), (1, 2), (2, 3)}


@pytest.mark.skipif(
    "native" not in available_backends(), reason="native backend unavailable (no C compiler)"
)
@pytest.mark.parametrize("compile_", [False, True])
def test_joint_native_solves_the_compact_rows_like_the_torch_active_set(compile_):
    """joint + native: the C kernel on the shield's compact rows gives the torch active
    set's actions (and DAQP's, whose QP is the same), eager and behind the compiled build."""
    g = torch.Generator().manual_seed(23)
    x, v, obs = safe_states(g, 48, 4, 2, 1.0)
    native = make_shield("joint", backend="native", compile=compile_)
    torch_ = make_shield("joint")
    daqp = make_shield("joint", backend="daqp")
    assert isinstance(native._strategy, NativeCompact)
    assert not isinstance(torch_._strategy, NativeCompact)
    _, total = same_joint_actions(native, torch_, g, x, v, obs, also=(daqp, 1e-7))
    assert total > 0


@pytest.mark.skipif(
    "native" not in available_backends(), reason="native backend unavailable (no C compiler)"
)
def test_joint_native_errors_early_and_falls_back_if_the_kernel_raises(monkeypatch):
    with pytest.raises(ValueError, match="n_agents <= 16"):
        make_shield("joint", n=17, backend="native")
    from safe_coverage.shield.backends import native

    def broken(*args, **kwargs):
        raise OSError("kernel gone")

    monkeypatch.setattr(native, "native_compact", broken)
    g = torch.Generator().manual_seed(5)
    x, v, obs = safe_states(g, 16, 4, 2, 1.0)
    shield = make_shield("joint", backend="native")
    u = adversarial(g, x, v, obs, "scatter")
    with pytest.warns(RuntimeWarning, match="native kernel raised OSError"):
        out = shield.filter(u, x, v, obs)
    assert bool(torch.isfinite(out.action).all())
    need = out.info["n_qp"]
    assert need > 0 and int(out.fallback.sum()) >= 1
    worst, broken_graph = shield.violations(out.action, x, v, obs)
    assert float(worst.max()) <= 1e-9 and not bool(broken_graph.any())


# ------------------------------------------------------------- what a plugin declares
def test_a_registered_backend_supplies_its_own_solve_strategy():
    """A backend added with register_backend answers QPBackend.solve_strategy; the shield
    asks it once per mode and solves every step through it (here: a strategy that counts
    its calls and solves with every kept row at once), with the generic path's answer."""
    from safe_coverage.shield.backends import register_backend
    from safe_coverage.shield.backends.torch_backend import TorchBackend
    from safe_coverage.shield.solve import ConstraintGeneration

    asked = []

    class Counting(ConstraintGeneration):
        calls = 0

        def solve(self, problems, warn):
            type(self).calls += 1
            return super().solve(problems, warn)

    class CountingTorch(TorchBackend):
        name = "counting-torch"

        def solve_strategy(self, mode, *, n_agents, compile):
            asked.append((mode, n_agents, compile))
            return Counting(self, self.name, rounds=0, tightening=1e-9)

    register_backend("counting-torch", CountingTorch, overwrite=True)
    g = torch.Generator().manual_seed(31)
    x, v, obs = safe_states(g, 16, 4, 2, 1.0)
    for mode in ("joint", "decentralized"):
        Counting.calls = 0
        own = make_shield(mode, backend="counting-torch")
        ref = make_shield(
            mode, backend_settings={"method": "enumerate"} if mode != "joint" else None
        )
        u = adversarial(g, x, v, obs, "collide")
        out, want = own.filter(u, x, v, obs), ref.filter(u, x, v, obs)
        assert Counting.calls == 1 and out.info["qp_calls"] == 1 and out.info["n_qp"] > 0
        torch.testing.assert_close(out.action, want.action, atol=1e-9, rtol=0)
        assert torch.equal(out.fallback, want.fallback)
    assert asked == [("joint", 4, False), ("decentralized", 4, False)]


def test_what_the_shield_asks_of_a_builder_is_declared_on_the_base_class():
    """reads_obstacles makes the shield read the obstacle key; check_dynamics's text is
    warned at construction; supports_decentralized gates decentralized mode."""
    from safe_coverage.shield.constraints import ConstraintBuilder, Rows

    class NearObstacles(ConstraintBuilder):
        name = "near_obstacles"
        reads_obstacles = True
        seen: list[int] = []

        def linearize(self, state):
            self.seen.append(state.n_obstacles)
            B, N = state.batch_size, state.n_agents
            g = state.xi.new_zeros(B, N, 1, 2)
            h = state.xi.new_ones(B, N, 1)
            return Rows(g, h, torch.zeros_like(h, dtype=torch.bool), "agent")

        def margin(self, state, u):
            return torch.full((state.batch_size, state.n_agents, 1), math.inf, dtype=u.dtype)

        def check_dynamics(self, dynamics):
            return "too fast for this barrier" if dynamics.v_max > 0.5 else None

    with pytest.warns(UserWarning, match="CBFShield: too fast for this barrier"):
        sh = CBFShield([NearObstacles()], dynamics=DYN, n_agents=3)
    assert sh._needs_obstacles and NearObstacles().supports_decentralized()
    g = torch.Generator().manual_seed(2)
    x, v, obs = safe_states(g, 4, 3, 2, 1.0)
    sh.filter(adversarial(g, x, v, obs, "random"), x, v, obs)
    assert NearObstacles.seen == [2]
    plain = CBFShield(paper_builders()[:1], dynamics=DYN, n_agents=3)
    assert not plain._needs_obstacles  # collision only: the obstacle key is never read

    class Concave(ConstraintBuilder):
        name = "concave_pair"
        coupling = "pair"

    assert not Concave().supports_decentralized()
