"""Hand-computed and brute-force checks of `shield/constraints/connectivity.py`: the
spanning forest, graph connectivity, critical edges, the joint requirement and its
pull-back, and the decentralized rows."""

from __future__ import annotations

import itertools
import math
import random

import pytest
import torch

from safe_coverage.shield import DoubleIntegrator
from safe_coverage.shield.constraints import ConnectivityBuilder, ShieldState, critical_edges
from safe_coverage.shield.constraints.connectivity import graph_connected, spanning_tree_edges

D = torch.float64
DYN = DoubleIntegrator(0.5, 1.0, 2.0)


def state(x, v=None) -> ShieldState:
    x = torch.as_tensor(x, dtype=D)
    v = torch.zeros_like(x) if v is None else torch.as_tensor(v, dtype=D)
    return ShieldState(x, v, x.new_zeros(x.shape[0], 0, 2), DYN)


def edge_set(m: torch.Tensor) -> set[tuple[int, int]]:
    n = m.shape[-1]
    return {(i, j) for i in range(n) for j in range(i + 1, n) if bool(m[i, j])}


def components(n: int, edges) -> list[int]:
    """Component label of every node, by breadth-first search."""
    nbr = {a: set() for a in range(n)}
    for i, j in edges:
        nbr[i].add(j)
        nbr[j].add(i)
    label = [-1] * n
    for root in range(n):
        if label[root] >= 0:
            continue
        label[root], queue = root, [root]
        while queue:
            a = queue.pop()
            for b in nbr[a]:
                if label[b] < 0:
                    label[b] = root
                    queue.append(b)
    return label


def kruskal(d2: list[list[float]], r2: float) -> tuple[set[tuple[int, int]], float]:
    """A minimum spanning forest of the pairs with `d2 <= r2` (plain union-find) and its
    total length."""
    n = len(d2)
    root = list(range(n))

    def find(a):
        while root[a] != a:
            a = root[a]
        return a

    edges, total = set(), 0.0
    pairs = sorted((d2[a][b], a, b) for a in range(n) for b in range(a + 1, n))
    for w, i, j in pairs:
        if w <= r2 and find(i) != find(j):
            root[find(i)] = find(j)
            edges.add((i, j))
            total += math.sqrt(w)
    return edges, total


# --- spanning_tree_edges ---------------------------------------------------------------------


@pytest.mark.parametrize("n", [1, 2, 3, 5, 7])
def test_spanning_forest_is_kruskals_on_random_teams(n):
    """Continuous random positions (no ties): the forest is unique, so Prim's and
    Kruskal's agree edge for edge, env by env; the radius splits some teams."""
    g = torch.Generator().manual_seed(n)
    x = torch.rand(8, n, 2, generator=g, dtype=D) * 9.0
    d2 = torch.cdist(x, x).square()
    for dtype in (D, torch.float32):
        tree = spanning_tree_edges(d2.to(dtype), 4.5)
        assert tree.dtype == torch.bool and tree.shape == (8, n, n)
        assert torch.equal(tree, tree.transpose(-1, -2)) and not tree.diagonal(0, -2, -1).any()
        for b in range(8):
            want, _ = kruskal(d2[b].tolist(), 20.25)
            assert edge_set(tree[b]) == want, (dtype, b)
    if n >= 5:  # the sample has split and whole teams
        n_comp = [len(set(components(n, kruskal(d2[b].tolist(), 20.25)[0]))) for b in range(8)]
        assert min(n_comp) == 1 and max(n_comp) > 1


def test_spanning_forest_with_ties_and_split_teams():
    """Integer grids (many equal lengths) and isolated agents: a spanning forest of the
    communication graph (`N - c` edges joining each component) of Kruskal's length."""
    rng = random.Random(3)
    envs = [[(rng.randrange(5), rng.randrange(5)) for _ in range(6)] for _ in range(12)]
    envs.append([(0, 0), (9, 9), (1, 0), (9, 8), (20, 0), (2, 0)])  # components {0,2,5}, {1,3}, {4}
    envs.append([(50, 0), (0, 0), (1, 0), (2, 0), (40, 0), (3, 0)])  # agent 0 alone
    x = torch.tensor(envs, dtype=D)
    d2 = torch.cdist(x, x).square().round()  # exact integer squared lengths
    tree = spanning_tree_edges(d2, math.sqrt(2.0))
    for b in range(len(envs)):
        graph = [(i, j) for i in range(6) for j in range(i + 1, 6) if d2[b, i, j] <= 2.0]
        got = edge_set(tree[b])
        assert got <= set(graph)
        want, length = kruskal(d2[b].tolist(), 2.0)
        assert len(got) == len(want) and components(6, got) == components(6, graph)
        assert sum(math.sqrt(d2[b, i, j]) for i, j in got) == pytest.approx(length, abs=1e-9)
    assert edge_set(tree[-2]) == {(0, 2), (2, 5), (1, 3)}
    assert edge_set(tree[-1]) == {(1, 2), (2, 3), (3, 5)}


def test_spanning_forest_breaks_ties_in_the_order_agents_join():
    """The unit square 0-1-2-3 (sides 1, diagonals sqrt 2), edges up to 1: Prim from 0 takes
    1 (the lower of 1 and 3), then 2 (via 1), then 3; 3's links to 0 and 2 tie, and it keeps
    the one to the agent that joined first (0). Radius inclusive: a side of exactly 1 is an edge."""
    x = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]], dtype=D)
    d2 = torch.cdist(x, x).square().round()
    assert edge_set(spanning_tree_edges(d2, 1.0)[0]) == {(0, 1), (1, 2), (0, 3)}
    assert edge_set(spanning_tree_edges(d2, 0.99)[0]) == set()
    # the docstring's line
    x = torch.tensor([[[0.0, 0.0], [2.0, 0.0], [4.0, 0.0]]])
    assert edge_set(spanning_tree_edges(torch.cdist(x, x).square(), 6.0)[0]) == {(0, 1), (1, 2)}


# --- graph_connected ---------------------------------------------------------------------------


def test_graph_connected_is_breadth_first_search():
    g = torch.Generator().manual_seed(1)
    p = torch.linspace(0.2, 0.9, 6).view(2, 3, 1, 1)  # edge densities per graph
    seen = set()
    for n in range(0, 9):
        up = (torch.rand(2, 3, n, n, generator=g) < p).triu(1)
        adj = up | up.transpose(-1, -2)
        got = graph_connected(adj)
        assert got.dtype == torch.bool and got.shape == (2, 3)
        for a, b in itertools.product(range(2), range(3)):
            want = len(set(components(n, edge_set(adj[a, b])))) <= 1
            assert bool(got[a, b]) == want, (n, a, b)
            seen.add((n > 3, want))
    assert len(seen) == 4  # connected and split graphs of 4 agents or more
    # a path needs n - 1 hops: the squaring must reach from one end to the other
    for n in (2, 3, 4, 5, 8, 9, 17):
        path = torch.zeros(n, n, dtype=torch.bool)
        idx = torch.arange(n - 1)
        path[idx, idx + 1] = path[idx + 1, idx] = True
        cut = path.clone()
        cut[n - 2, n - 1] = cut[n - 1, n - 2] = False
        assert graph_connected(torch.stack([path, cut])).tolist() == [True, False]
    # one agent, or none: connected; the result has the batch shape
    for n in (0, 1):
        assert graph_connected(torch.zeros(3, n, n, dtype=torch.bool)).tolist() == [True] * 3


# --- critical_edges / critical_pairs -------------------------------------------------------------


def exact_dist2(x: torch.Tensor) -> torch.Tensor:
    return (x.unsqueeze(-2) - x.unsqueeze(-3)).square().sum(-1)


def test_critical_edges_at_the_exact_radii_and_with_tied_lengths():
    """R_c = 6, R_eps = 3, squared lengths exact. Env 0: 0-1 and 1-2 of 5 m, 0-2 of exactly
    R_c = 6 m (an edge: the radius is inclusive): all three far, none near, so all
    critical; 0-1 and 1-2 tie for the shortest, so no edge is *strictly* shortest and
    Remark 2 keeps all three. Env 1: 0-1 of exactly R_eps = 3 m is near (not critical);
    0-2 (5 m) and 1-2 (sqrt 34) are critical (0 is near 1 but not near 2, 1 near 0 but not
    near 2); the triangle is not all critical, nothing dropped. Agent 3 is out of range."""
    x = torch.tensor([[[0.0, 0.0], [3.0, 4.0], [6.0, 0.0], [30.0, 30.0]],
                      [[0.0, 0.0], [3.0, 0.0], [0.0, 5.0], [30.0, 30.0]]], dtype=D)
    want_crit = [{(0, 1), (1, 2), (0, 2)}, {(0, 2), (1, 2)}]
    crit, kept = critical_edges(exact_dist2(x), 6.0, 3.0)
    s = state(x)
    b_crit, b_kept = ConnectivityBuilder(6.0, 3.0).critical_pairs(s)
    b_crit, b_kept = s.pairs_to_matrix(b_crit, False), s.pairs_to_matrix(b_kept, False)
    for c, k in ((crit, kept), (b_crit, b_kept)):
        for b in range(2):
            assert torch.equal(c[b], c[b].T) and torch.equal(k[b], k[b].T)
            assert edge_set(c[b]) == want_crit[b] and edge_set(k[b]) == want_crit[b]
    # the triangle rule drops a strictly shortest edge: shorten 0-1 to 4.5 m
    x[0, 1] = torch.tensor([2.7, 3.6], dtype=D)  # |x1| = 4.5, |x1 - x2| = sqrt(23.4)
    crit, kept = critical_edges(exact_dist2(x), 6.0, 3.0)
    assert edge_set(crit[0]) == {(0, 1), (1, 2), (0, 2)} and edge_set(kept[0]) == {(1, 2), (0, 2)}
    assert torch.equal(kept[0], kept[0].T)


# --- check_dynamics (Lemma 2) -----------------------------------------------------------------


def test_check_dynamics_is_lemma_2s_speed_bound():
    # (R_c - R_eps) / (6 dt) = 3 / 3 = 1 m/s with dt = 0.5; 6 / 1.5 = 4 m/s with dt = 0.25
    b = ConnectivityBuilder(6.0, 3.0)
    assert b.check_dynamics(DoubleIntegrator(0.5, 1.0, 2.0)) is None  # at the bound
    assert b.check_dynamics(DoubleIntegrator(0.5, 1.0 + 1e-12, 3.0)) is None  # rounding
    assert b.check_dynamics(DoubleIntegrator(0.5, 0.2, 2.0)) is None
    assert b.check_dynamics(DoubleIntegrator(0.5, 1.5, 3.0)) == (
        "v_max=1.5 breaks Lemma 2's bound v_max <= (R_c - R_eps)/(6 dt) = 1; the "
        "critical-edge barrier is then not a sufficient proxy for connectivity (joint "
        "mode still checks the graph)"
    )
    assert b.check_dynamics(DoubleIntegrator(0.5, 1.0 + 1e-9, 3.0)).startswith(
        "v_max=1.000000001 breaks Lemma 2's bound")
    wide = ConnectivityBuilder(7.0, 1.0)
    assert wide.check_dynamics(DoubleIntegrator(0.25, 4.0, 16.0)) is None
    assert "= 4;" in wide.check_dynamics(DoubleIntegrator(0.25, 4.1, 16.4))
    assert "= 0.8;" in ConnectivityBuilder(6.0, 3.6).check_dynamics(DoubleIntegrator(0.5, 1.0, 2.0))


# --- the robust forms and the memo ------------------------------------------------------------


def robust(builder: ConnectivityBuilder, error: float) -> ConnectivityBuilder:
    builder.set_error(error)
    return builder


def line_state() -> ShieldState:
    """Agents at x = 0, 5, 9: pairs (0,1) 5 m, (0,2) 9 m (no edge), (1,2) 4 m; both edges
    far (R_eps = 3) with no common near neighbour: critical, and kept."""
    return state([[[0.0, 0.0], [5.0, 0.0], [9.0, 0.0]]])


def test_tightening_by_hand():
    """eta = 0.5, R_c = 6: h = 11, 0, 20 (clamped at 0 for the 9 m pair), the disc radii
    t = sqrt(25 + 5.5), sqrt(81 + 0) = 9, sqrt(16 + 10); with E = 0.5 the tightening is
    2 E t - E^2 on the kept edges, 0 elsewhere; a quarter of it per agent slot."""
    s = line_state()
    assert ConnectivityBuilder(6.0, 3.0).tightening(s) is None
    assert ConnectivityBuilder(6.0, 3.0).local_tightening(s) is None
    b = robust(ConnectivityBuilder(6.0, 3.0), 0.5)
    t01, t12 = math.sqrt(30.5) - 0.25, math.sqrt(26.0) - 0.25
    tight = b.tightening(s)
    assert tight.shape == (1, 3, 1) and tight.dtype == D
    assert tight[0, :, 0].tolist() == pytest.approx([t01, 0.0, t12], abs=1e-14)
    assert b._disc(s)[0].tolist() == pytest.approx([math.sqrt(30.5), 9.0, math.sqrt(26.0)], abs=1e-14)
    loc = b.local_tightening(s)
    assert loc.shape == (1, 3, 2)  # agent a, its others in order: 0: (1, 2), 1: (0, 2), 2: (0, 1)
    assert loc[0].flatten().tolist() == pytest.approx(
        [t01 / 4, 0.0, t01 / 4, t12 / 4, 0.0, t12 / 4], abs=1e-14)
    # another error on a fresh state
    b2 = robust(ConnectivityBuilder(6.0, 3.0), 0.25)
    assert b2.tightening(line_state())[0, :, 0].tolist() == pytest.approx(
        [0.5 * math.sqrt(30.5) - 0.0625, 0.0, 0.5 * math.sqrt(26.0) - 0.0625], abs=1e-14)


def test_pull_back_radius_is_the_robust_graphs_where_that_graph_is_connected():
    """R_c = 6, E = 0.5: radius 5.5 (5.5^2 = 30.25) where the team is connected at 5.5 m
    (spacing 5, spacing exactly 5.5), R_c^2 = 36 where it is not (spacing 5.75)."""
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]],
                      [[0.0, 0.0], [5.75, 0.0], [11.5, 0.0]],
                      [[0.0, 0.0], [5.5, 0.0], [11.0, 0.0]]], dtype=D)
    nominal = ConnectivityBuilder(6.0, 3.0)
    r2 = nominal._pull_back_radius2(state(x))
    assert isinstance(r2, float) and r2 == 36.0
    b = robust(ConnectivityBuilder(6.0, 3.0), 0.5)
    assert b.graph_radius == 5.5 and nominal.graph_radius == 6.0
    r2 = b._pull_back_radius2(state(x))
    assert r2.dtype == D and r2.tolist() == [30.25, 36.0, 30.25]
    r2 = b._pull_back_radius2(ShieldState(x.float(), torch.zeros_like(x.float()),
                                          torch.zeros(3, 0, 2), DYN))
    assert r2.dtype == torch.float32 and r2.tolist() == [30.25, 36.0, 30.25]


def test_every_memo_entry_is_named_by_and_holds_its_builder():
    """The builder memoises each form once per step under `<name>/<id>` with itself as owner
    (ShieldState.memo), so a later builder that takes a freed id never reads it."""
    b = robust(ConnectivityBuilder(6.0, 3.0), 0.25)
    s = line_state()
    d = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]]], dtype=D)
    b.stop_rows(s), b.local_rows(s), b.local_tightening(s), b.local_margin(s, s.u_stop)
    b.joint_requirement(s, d, torch.ones(1, dtype=D))
    names = {"critical", "connectivity_active", "connectivity_disc", "connectivity_tightening",
             "stop_rows", "local_rows", "connectivity_local", "pull_back_radius2", "connected_now"}
    mine = {k.rsplit("/", 1)[0] for k in s.cache if isinstance(k, str) and k.endswith(f"/{id(b)}")}
    assert mine == names
    assert all(s.cache[f"{k}/{id(b)}"][0] is b for k in names)
    for form in (b.tightening, b._disc, b._pull_back_radius2, b.active, b.stop_rows, b.local_rows):
        assert form(s) is form(s)


# --- the joint requirement: the predicted graph and its pull-back ---------------------------


SHRINK = 1 - 1e-9  # the bottleneck is taken just inside the crossing


def joint_envs():
    """Zero velocity (u_stop = 0, xi = x), dt^2 = 0.25, alpha = 10 along `d`:
    A: line 0, 5, 10; agent 2 moves +x at 1: pair (1, 2) is 5 + alpha / 4 long, leaves
       R_c = 6 at alpha = 4 (5.5 at 2).
    B: the same line, agent 2 at 2: leaves 6 at alpha = 2 (5.5 at 1).
    C: 0, 5, 13: disconnected now (8 m; within 14.7 = 6^1.5): nothing to keep.
    D: the line at rest: stays connected.
    E: triangle (0,0), (5,0), (2.5,4); agent 1 moves +x at 1: 0-1 leaves 6 at alpha = 4,
       but 1 stays linked through 2 until |(2.5 + alpha/4, -4)| = 6, alpha = 8 sqrt 5 - 10."""
    x = torch.tensor([[[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]],
                      [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]],
                      [[0.0, 0.0], [5.0, 0.0], [13.0, 0.0]],
                      [[0.0, 0.0], [5.0, 0.0], [10.0, 0.0]],
                      [[0.0, 0.0], [5.0, 0.0], [2.5, 4.0]]], dtype=D)
    d = torch.zeros_like(x)
    d[0, 2, 0], d[1, 2, 0], d[2, 2, 0], d[4, 1, 0] = 1.0, 2.0, 1.0, 1.0
    return state(x), d, torch.full((5,), 10.0, dtype=D)


def test_joint_requirement_pulls_back_to_the_bottleneck(monkeypatch):
    s, d, alpha = joint_envs()
    b = ConnectivityBuilder(6.0, 3.0)
    want = [4 * SHRINK, 2 * SHRINK, 10.0, 10.0, (8 * math.sqrt(5) - 10) * SHRINK]
    got = b.joint_requirement(s, d, alpha)
    assert got.dtype == D and got.tolist() == pytest.approx(want, rel=1e-12)
    assert got[0] < 4 and got[1] < 2 and got[4] < 8 * math.sqrt(5) - 10
    assert b.requirement_holds(s, d, alpha).tolist() == [False, False, True, True, False]
    # at alpha = 4 exactly env A's pair is exactly R_c long: still an edge, nothing to pull back
    at = torch.tensor([4.0, 2.0, 10.0, 10.0, 1.0], dtype=D)
    assert b.joint_requirement(s, d, at).tolist() == at.tolist()
    assert b.requirement_holds(s, d, at).all()
    # the branch-free form (under torch.compile) gives the same
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    assert b.joint_requirement(s, d, alpha).tolist() == pytest.approx(want, rel=1e-12)
    assert b.joint_requirement(s, d, at).tolist() == at.tolist()


def test_joint_requirement_pulls_back_to_the_robust_graph(monkeypatch):
    """E = 0.5: the graph radius is 5.5 where the team is connected at 5.5 m (A, B, D, E),
    so A and B are pulled back to alpha = 2 and 1; C keeps R_c (and is disconnected now)."""
    s, d, alpha = joint_envs()
    b = robust(ConnectivityBuilder(6.0, 3.0), 0.5)
    # E at 5.5: 0-1 at 5 + alpha/4 = 5.5 (alpha = 2), 1-2 at (2.5 + alpha/4)^2 + 16 = 30.25
    e = 4 * (math.sqrt(14.25) - 2.5)
    want = [2 * SHRINK, 1 * SHRINK, 10.0, 10.0, e * SHRINK]
    assert b.joint_requirement(s, d, alpha).tolist() == pytest.approx(want, rel=1e-12)
    assert b.requirement_holds(s, d, alpha).tolist() == [False, False, True, True, False]
    one = torch.tensor([1.0, 1.0, 1.0, 1.0, 1.0], dtype=D)  # B's pair exactly 5.5: holds
    assert b.requirement_holds(s, d, one).all()
    assert b.joint_requirement(s, d, one).tolist() == [1.0] * 5
    monkeypatch.setattr(torch.compiler, "is_compiling", lambda: True)
    # agents at 0, 5, 9, agent 2 moving away: the 4 m pair is 5.5 m long at alpha = 6
    assert b.joint_requirement(line_state(), d[:1], alpha[:1]).tolist() == pytest.approx(
        [6 * SHRINK], rel=1e-12)
    assert b.joint_requirement(s, d, alpha).tolist() == pytest.approx(want, rel=1e-12)


def test_joint_requirement_on_an_edge_exactly_at_the_radius_and_without_the_check():
    """Two agents exactly R_c apart (an edge), moving apart: the graph breaks at once, so
    alpha is pulled back to 0; without the graph check, or with one agent, alpha stays."""
    x = torch.tensor([[[0.0, 0.0], [6.0, 0.0]]], dtype=D)
    s, d = state(x), torch.tensor([[[0.0, 0.0], [1.0, 0.0]]], dtype=D)
    alpha = torch.tensor([3.0], dtype=D)
    assert ConnectivityBuilder(6.0, 3.0).joint_requirement(s, d, alpha).tolist() == [0.0]
    assert ConnectivityBuilder(6.0, 3.0).requirement_holds(s, d, alpha).tolist() == [False]
    off = ConnectivityBuilder(6.0, 3.0, check_graph=False)
    assert off.joint_requirement(s, d, alpha) is alpha
    held = off.requirement_holds(s, d, alpha)
    assert held.dtype == torch.bool and held.tolist() == [True]
    one = state(torch.zeros(2, 1, 2))
    d1, a1 = torch.ones(2, 1, 2, dtype=D), torch.ones(2, dtype=D)
    assert ConnectivityBuilder(6.0, 3.0).joint_requirement(one, d1, a1) is a1
    assert ConnectivityBuilder(6.0, 3.0).requirement_holds(one, d1, a1).tolist() == [True, True]


def test_bottleneck_by_hand():
    """Env E of `joint_envs` alone: the edges leave R_c at alpha = inf (0-2), 8 sqrt 5 - 10
    (1-2) and 4 (0-1); the largest tau whose edges t >= tau connect the team is the 1-2 one.
    The radius defaults to R_c."""
    s, d, alpha = joint_envs()
    b = ConnectivityBuilder(6.0, 3.0)
    present = s.pair_dist2 <= 36.0
    out = b._bottleneck(s, s.pairwise(d), present, alpha)
    want = [4 * SHRINK, 2 * SHRINK, 0.0, 10.0, (8 * math.sqrt(5) - 10) * SHRINK]
    assert out.tolist() == pytest.approx(want, rel=1e-12)
    r2 = torch.full((5,), 30.25, dtype=D)
    out = b._bottleneck(s, s.pairwise(d), present, alpha, radius2=r2)
    assert out[:2].tolist() == pytest.approx([2 * SHRINK, SHRINK], rel=1e-12)


# --- the decentralized rows: the midpoint disc --------------------------------------------------


def moving_state(reach=None) -> ShieldState:
    """xi = x + dt v = (0.1, 0), (5.9, 0), (5.9, 3.8): pairs (0,1) 5.8 m and (1,2) 3.8 m are
    kept (h = 2.36 and 21.56, eta h / 4 = 0.295 and 2.695), (0,2) is out of range."""
    x = torch.tensor([[[0.0, 0.0], [5.9, 0.0], [5.9, 4.0]]], dtype=D)
    v = torch.tensor([[[0.2, 0.0], [0.0, 0.0], [0.0, -0.4]]], dtype=D)
    s = ShieldState(x, v, x.new_zeros(1, 0, 2), DYN, reach=reach)
    return s


def midpoint_discs(s: ShieldState, error: float = 0.0):
    """For agent a and its s-th other o: (d = xi_a - xi_o, the disc's radius
    sqrt(|d|^2 / 4 + eta h+ / 4), robust: (radius - E / 2) (1 - 1e-7), kept), in plain Python."""
    xi = s.xi[0].tolist()
    kept = {(0, 1), (1, 2)}
    out = []
    for a in range(3):
        row = []
        for o in [k for k in range(3) if k != a]:
            d = (xi[a][0] - xi[o][0], xi[a][1] - xi[o][1])
            d2 = d[0] ** 2 + d[1] ** 2
            h = max(36.0 - d2, 0.0)
            r = math.sqrt(d2 / 4 + 0.5 * h / 4)
            if error:
                r = max(r - error / 2, 0.0) * (1 - 1e-7)
            row.append((d, r, (min(a, o), max(a, o)) in kept))
        out.append(row)
    return out


def test_local_margin_is_the_midpoint_disc():
    s = moving_state()
    b = ConnectivityBuilder(6.0, 3.0)
    delta = torch.tensor([[[1.0, -0.5], [0.0, 2.0], [-1.5, 0.5]]], dtype=D)
    m = b.local_margin(s, s.u_stop + delta)
    assert m.shape == (1, 3, 2)
    discs = midpoint_discs(s)
    for a in range(3):
        for k, (d, r, kept) in enumerate(discs[a]):
            p = (0.5 * d[0] + 0.25 * delta[0, a, 0].item(), 0.5 * d[1] + 0.25 * delta[0, a, 1].item())
            want = r * r - p[0] ** 2 - p[1] ** 2 if kept else math.inf
            assert m[0, a, k].item() == pytest.approx(want, abs=1e-12), (a, k)
    # the stop action keeps the margin eta h / 4 >= 0; the quadratic along a direction agrees
    assert b.local_margin(s, s.u_stop)[0, 0, 0].item() == pytest.approx(0.295, abs=1e-12)
    qa, qb, qc = b.local_quadratic(s, delta)
    for alpha in (0.5, 2.0):
        m = b.local_margin(s, s.u_stop + alpha * delta)
        q = qa * alpha * alpha + qb * alpha + qc
        assert torch.allclose(torch.where(torch.isinf(m), 0.0, m),
                              torch.where(torch.isinf(q), 0.0, q), atol=1e-12)


def test_local_tangent_rows_are_half_the_pair_row_by_hand():
    """The tangent of agent a's midpoint disc at the stop action, as a unit row:
    (xi_ao / |xi_ao|) . delta_a <= eta h+ / (4 dt^2 |xi_ao|). On `line_state`: pair (0,1)
    (5 m, eta h = 5.5): 5.5 / (4 * 0.25 * 5) = 1.1; pair (1,2) (4 m, eta h = 10): 2.5;
    pair (0,2): out of range (masked; eta h+ = 0)."""
    s = line_state()
    rows = ConnectivityBuilder(6.0, 3.0, linearization="tangent").local_rows(s)
    g, h, mask = rows
    assert rows.coupling == "agent" and rows.norm == 1.0 and g.shape == (1, 3, 2, 2)
    assert g[0, :, :, 0].tolist() == [[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0]]
    assert g[0, :, :, 1].abs().max().item() == 0.0
    assert h[0].flatten().tolist() == pytest.approx([1.1, 0.0, 1.1, 2.5, 0.0, 2.5], abs=1e-12)
    assert mask[0].tolist() == [[True, False], [True, True], [False, True]]
    # another share of the pair row: a quarter for each agent
    quarter = ConnectivityBuilder(6.0, 3.0, linearization="tangent").local_rows(line_state(), 0.25)
    assert quarter.h[0].flatten().tolist() == pytest.approx([0.55, 0.0, 0.55, 1.25, 0.0, 1.25], abs=1e-12)


@pytest.mark.parametrize("error", [0.0, 0.2, 4.0])
@pytest.mark.parametrize("chords", [1, 2])
def test_local_conservative_rows_are_the_chord_fan_of_the_midpoint_disc(chords, error):
    """Agent a's rows for other o: the chord fan of the disc |d/2 + dt^2 delta_a| <= r about
    delta_a = 0 (centre -d/2, z = 0 at distance |d|/2, over agent a's reach dt^2 reach_a),
    as unit rows n . delta_a <= slack / dt^2; every delta_a within the reach that meets them
    lies in the (robust) disc. With E = 4 the robust discs of the kept pairs have radii
    below 1 (2.95 - 2, 2.51 - 2) and no longer contain delta_a = 0."""
    from safe_coverage.shield.constraints._polygon import chord_fan

    reach = torch.tensor([[1.0, 3.0, 0.5]], dtype=D)
    s = moving_state(reach)
    b = ConnectivityBuilder(6.0, 3.0, chords=chords)
    if error:
        b.set_error(error)
    rows = b.local_rows(s)
    g, h, mask = rows
    k = 2 * chords
    assert rows.coupling == "agent" and rows.norm == 1.0
    assert g.shape == (1, 3, 2 * k, 2) and h.shape == mask.shape == (1, 3, 2 * k)
    gen = torch.Generator().manual_seed(chords)
    for a, row in enumerate(midpoint_discs(s, error)):
        for o, (d, r, kept) in enumerate(row):
            n, slack = chord_fan(torch.tensor(d, dtype=D), torch.tensor(0.5 * math.hypot(*d), dtype=D),
                                 torch.tensor(r, dtype=D), 0.25 * reach[0, a].item(), chords)
            sl = slice(o * k, (o + 1) * k)
            assert torch.allclose(g[0, a, sl], n, atol=1e-12, rtol=0)
            assert torch.allclose(h[0, a, sl], slack / 0.25, atol=1e-12, rtol=0)
            assert mask[0, a, sl].tolist() == [kept] * k
            # sampled inputs of agent a within its reach: the rows imply the disc
            ang = torch.rand(4000, generator=gen, dtype=D) * 2 * math.pi
            rad = reach[0, a] * torch.rand(4000, generator=gen, dtype=D).sqrt()
            delta = torch.stack([rad * ang.cos(), rad * ang.sin()], -1)
            ok = ((delta @ g[0, a, sl].T) <= h[0, a, sl]).all(-1)
            p = 0.5 * torch.tensor(d, dtype=D) + 0.25 * delta[ok]
            assert (ok.any() or error > 1) and (p.square().sum(-1) <= r * r + 1e-12).all()


# --- construction, edge rules and the pair rows ------------------------------------------------


def test_construction_refuses_bad_values_naming_the_field():
    b = ConnectivityBuilder(6.0, 3.0)
    assert (b.edges, b.triangle_rule, b.check_graph, b.linearization, b.chords, b.eta) == (
        "critical", True, True, "conservative", 1, 0.5)
    assert b.neighbour_radius == 6.0 and ConnectivityBuilder(6.0, 3.0, neighbour_radius=7).neighbour_radius == 7.0
    cases = [
        (dict(comm_radius=0.0), "ConnectivityBuilder.comm_radius=0.0: must be a positive finite number"),
        (dict(near_radius=-1.0), "ConnectivityBuilder.near_radius=-1.0: must be a positive finite number"),
        (dict(neighbour_radius=math.inf),
         "ConnectivityBuilder.neighbour_radius=inf: must be a positive finite number"),
        (dict(neighbour_radius=5.0), "ConnectivityBuilder.neighbour_radius=5.0: must be >= comm_radius = 6.0"),
        (dict(near_radius=6.0), "ConnectivityBuilder.near_radius=6.0: must be < comm_radius = 6.0"),
        (dict(edges="tree"),
         "ConnectivityBuilder.edges='tree'; accepted values: ['critical', 'all', 'mst']"),
        (dict(linearization="exact"),
         "ConnectivityBuilder.linearization='exact'; accepted values: ['conservative', 'tangent']"),
        (dict(chords=0), "ConnectivityBuilder.chords=0: must be an integer >= 1"),
    ]
    for kw, msg in cases:
        args = dict(comm_radius=6.0, near_radius=3.0) | kw
        with pytest.raises(ValueError) as err:
            ConnectivityBuilder(args.pop("comm_radius"), args.pop("near_radius"), **args)
        assert str(err.value) == msg


def test_edge_rules_by_hand():
    """Agents 0, (6, 0), (6, 2.5), (12, 0): 0-1 exactly R_c = 6 (an edge), 1-2 2.5 (near),
    0-2 6.5 and 1-3 6 (edges only up to neighbour_radius 6.5), 2-3 6.5."""
    x = torch.tensor([[[0.0, 0.0], [6.0, 0.0], [6.0, 2.5], [12.0, 0.0]]], dtype=D)
    s = state(x)  # pairs (0,1) (0,2) (0,3) (1,2) (1,3) (2,3)
    assert ConnectivityBuilder(6.0, 3.0, edges="all").active(s).tolist() == [
        [True, False, False, True, True, False]]
    assert ConnectivityBuilder(6.0, 3.0, edges="all", neighbour_radius=6.5).active(s).tolist() == [
        [True, True, False, True, True, True]]
    # the spanning tree: 1-2 (2.5), then 0-1 and 1-3 (6 each); 0-2, 2-3 (6.5) are longer
    assert ConnectivityBuilder(6.0, 3.0, edges="mst", neighbour_radius=6.5).active(s).tolist() == [
        [True, False, False, True, True, False]]
    assert ConnectivityBuilder(6.0, 3.0, edges="mst").active(s).tolist() == [
        [True, False, False, True, True, False]]
    # critical: 0-1 and 1-3 are far with no common near neighbour (2 is near 1 only)
    assert ConnectivityBuilder(6.0, 3.0).active(s).tolist() == [
        [True, False, False, False, True, False]]
    # critical_pairs itself applies the triangle rule by default
    from safe_coverage.shield.constraints import critical_pairs

    t = line_state().pairs
    d2 = torch.tensor([[25.0, 30.25, 36.0]], dtype=D)  # a triangle of 5, 5.5, 6 m: all critical
    crit, kept = critical_pairs(d2, t.third_ik, t.third_jk, 6.0, 3.0)
    assert crit.tolist() == [[True, True, True]] and kept.tolist() == [[False, True, True]]


def test_tangent_pair_rows_by_hand():
    """On `line_state`: g = 2 dt^2 xi_ij = xi_ij / 2, h = eta h+ (robust: minus the
    tightening), one row per pair, the norm |g| = 2 dt^2 |xi_ij|."""
    for error in (0.0, 0.5):
        b = ConnectivityBuilder(6.0, 3.0, linearization="tangent")
        if error:
            b.set_error(error)
        rows = b.stop_rows(line_state())
        assert rows.g.shape == (1, 3, 1, 2) and rows.h.shape == rows.mask.shape == (1, 3, 1)
        assert rows.g[0, :, 0].tolist() == [[-2.5, 0.0], [-4.5, 0.0], [-2.0, 0.0]]
        assert rows.norm.flatten().tolist() == pytest.approx([2.5, 4.5, 2.0], abs=1e-14)
        want = [5.5, 0.0, 10.0]
        if error:
            want = [5.5 - math.sqrt(30.5) + 0.25, 0.0, 10.0 - math.sqrt(26.0) + 0.25]
        assert rows.h.flatten().tolist() == pytest.approx(want, abs=1e-12)
        assert rows.mask.flatten().tolist() == [True, False, True] and rows.coupling == "pair"


@pytest.mark.parametrize("error", [0.0, 0.3, 5.0])
def test_conservative_pair_rows_are_the_chord_fan_of_the_disc(error):
    """The pair's disc |xi_ij + z| <= sqrt(|xi_ij|^2 + eta h+) (robust: radius - E, times
    1 - 1e-7) in z = dt^2 (delta_i - delta_j), over the reach dt^2 (reach_i + reach_j):
    rows g = dt^2 n, h = slack, norm dt^2."""
    from safe_coverage.shield.constraints._polygon import chord_fan

    reach = torch.tensor([[1.0, 3.0, 0.5]], dtype=D)
    s = moving_state(reach)
    b = ConnectivityBuilder(6.0, 3.0)
    if error:
        b.set_error(error)
    rows = b.stop_rows(s)
    assert rows.g.shape == (1, 3, 2, 2) and rows.norm == 0.25 and rows.coupling == "pair"
    xi = s.xi[0].tolist()
    for p, (i, j) in enumerate([(0, 1), (0, 2), (1, 2)]):
        d = (xi[i][0] - xi[j][0], xi[i][1] - xi[j][1])
        d2 = d[0] ** 2 + d[1] ** 2
        r = math.sqrt(d2 + 0.5 * max(36.0 - d2, 0.0))
        if error:
            r = max(r - error, 0.0) * (1 - 1e-7)
        n, slack = chord_fan(torch.tensor(d, dtype=D), torch.tensor(math.sqrt(d2), dtype=D),
                             torch.tensor(r, dtype=D), 0.25 * (reach[0, i] + reach[0, j]).item(), 1)
        assert torch.allclose(rows.g[0, p], 0.25 * n, atol=1e-12, rtol=0), p
        assert torch.allclose(rows.h[0, p], slack, atol=1e-12, rtol=0), p
        assert rows.mask[0, p].tolist() == [p != 1] * 2


def test_one_reachability_routine_for_the_env_and_the_shield():
    from safe_coverage.envs.graph import DENSE_REACHABILITY_MAX, is_connected, reachability
    from safe_coverage.shield.constraints.connectivity import graph_reachability

    g = torch.Generator().manual_seed(3)
    for n in (*range(1, 12), 17, 33, DENSE_REACHABILITY_MAX, DENSE_REACHABILITY_MAX + 3):
        p = torch.linspace(0.02, 0.6, 4).view(4, 1, 1, 1)  # sparse graphs split, dense ones don't
        w = torch.rand(4, 2, n, n, generator=g, dtype=D) * (torch.rand(4, 2, n, n, generator=g) < p)
        adj = w.triu(1) + w.triu(1).transpose(-1, -2)  # weighted, batched [4, 2]
        reach = reachability(adj)
        if n <= DENSE_REACHABILITY_MAX:
            assert torch.equal(reach, graph_reachability(adj > 0))
        assert torch.equal(is_connected(adj), graph_connected(adj > 0))
        assert torch.equal(graph_connected(adj > 0), reach[..., 0, :].all(-1))
        for a, b in itertools.product(range(4), range(2)):
            comp = components(n, edge_set(adj[a, b] > 0))
            want = torch.tensor([[comp[i] == comp[j] for j in range(n)] for i in range(n)])
            assert torch.equal(reach[a, b], want), (n, a, b)
