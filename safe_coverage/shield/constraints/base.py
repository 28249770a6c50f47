"""The one base class of every constraint builder, and the state it reads.

A constraint builder describes one family of discrete-time CBF conditions (paper eq. 3)

.. math::

    m(u) \\;=\\; h(\\xi_{k+1}(u)) - (1 - \\eta)\\, h(\\xi_k) \\;\\ge\\; 0,
    \\qquad \\xi_{k+1}(u) = \\xi_k + \\Delta t\\, v_k + \\Delta t^2 u ,

for a batch of environments, in two ways:

1. :meth:`ConstraintBuilder.linearize` -- linear inequalities ``G u <= h`` for the QP,
   the first-order expansion of :math:`m` at the stop action
   :math:`u_{stop} = -v/\\Delta t` (where :math:`\\xi_{k+1} = \\xi_k`), and
2. :meth:`ConstraintBuilder.margin` -- the *exact* condition :math:`m(u)` at any
   candidate ``u``; the certificate (:mod:`safe_coverage.shield.certificate`) uses it
   to verify the QP's answer and to pull it back towards :math:`u_{stop}`.

Everything is batched: no Python loops over environments or agents.

Writing a new builder
---------------------

A builder is one small file. Say the UAVs must stay out of a disc of radius
``r`` around a fixed no-fly centre ``c`` (one agent-level barrier per UAV,
:math:`h(\\xi_i) = \\|\\xi_i - c\\|^2 - r^2`)::

    import torch
    from safe_coverage.shield.constraints import ConstraintBuilder, Rows

    class NoFlyZone(ConstraintBuilder):
        name = "no_fly"
        coupling = "agent"          # rows involve one agent each ("pair" for i<j pairs)

        def __init__(self, center, radius, *, eta=0.5):
            super().__init__(eta=eta)
            self.register_buffer("center", torch.as_tensor(center, dtype=torch.float64))
            self.radius = float(radius)

        def _h(self, xi):                                  # [B, N, 2] -> [B, N, 1]
            return ((xi - self.center.to(xi)) ** 2).sum(-1, keepdim=True) - self.radius**2

        def linearize(self, state):
            # m(u) ~ eta h + dh/dxi . dt^2 (u - u_stop)  >= 0   <=>   g . u <= rhs
            e = state.xi - self.center.to(state.xi)        # [B, N, 2]
            g = (-2 * state.dt2 * e).unsqueeze(-2)         # [B, N, 1, 2]
            h = self.eta * self._h(state.xi) + (g * state.u_stop.unsqueeze(-2)).sum(-1)
            return Rows(g=g, h=h, mask=torch.ones_like(h, dtype=torch.bool), coupling="agent")

        def margin(self, state, u):                        # exact condition, [B, N, 1]
            return self._h(state.predict(u)) - (1 - self.eta) * self._h(state.xi)

That is all: ``CBFShield([..., NoFlyZone((5, 5), 1.0)], ...)`` now enforces it in both
modes, certified. Optional overrides: :meth:`~ConstraintBuilder.quadratic` (the
coefficients of :math:`m` along a line, otherwise interpolated from three calls of
:meth:`margin` -- every :math:`m` that is quadratic in :math:`\\xi_{k+1}` or
:math:`v_{k+1}` is a quadratic in ``u``), and, for pairwise builders whose :math:`m`
is not convex in ``u``, :meth:`~ConstraintBuilder.local_margin` (the condition each
agent certifies on its own in decentralized mode; see
:class:`~safe_coverage.shield.constraints.ConnectivityBuilder`).

Layouts (``B`` environments, ``N`` agents, ``P = N(N-1)/2`` pairs ``i < j`` in the
order of :class:`PairIndex`):

- ``coupling == "agent"``: rows ``g [B, N, r, 2]`` acting on ``u_i``; margins ``[B, N, c]``.
- ``coupling == "pair"``: rows ``g [B, P, r, 2]`` acting on ``u_i - u_j``; margins
  ``[B, P, c]``.

Inactive rows carry ``mask == False``; inactive margins are ``+inf``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import torch
from torch import Tensor, nn

from safe_coverage.shield.dynamics import DoubleIntegrator

__all__ = [
    "ConstraintBuilder",
    "Rows",
    "ShieldState",
    "PairIndex",
    "check_eta",
    "first_crossing",
    "dot",
    "sqnorm",
    "clamp_tiny",
]


def dot(a: Tensor, b: Tensor) -> Tensor:
    """``a . b`` over a last dim of size 2 (broadcasting); much faster than ``(a * b).sum(-1)``."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def clamp_tiny(x: Tensor) -> Tensor:
    """``x`` clamped below at the smallest normal number of its dtype (safe to divide by)."""
    return x.clamp_min(torch.finfo(x.dtype).tiny)


def sqnorm(a: Tensor) -> Tensor:
    """``||a||^2`` over a last dim of size 2."""
    x, y = a[..., 0], a[..., 1]
    return x * x + y * y


def first_crossing(a: Tensor, b: Tensor, c: Tensor) -> Tensor:
    """First ``alpha >= 0`` where ``q(alpha) = a alpha^2 + b alpha + c`` turns negative.

    Elementwise and exact (closed form, the cancellation-free root formulas), never NaN
    for ``c`` finite or ``+inf``: ``+inf`` where ``q`` stays non-negative on
    ``[0, inf)``, ``0`` where ``q(0) = c < 0`` (or ``c = 0`` and ``q`` decreases).
    Since ``q(0) >= 0``, ``q >= 0`` on ``[0, first_crossing]``.
    """
    disc = b * b - 4.0 * a * c
    s = torch.sqrt(torch.clamp(torch.nan_to_num(disc, nan=0.0, posinf=0.0), min=0.0))
    inf = torch.full_like(c, math.inf)
    concave = a < 0
    # a < 0: exactly one root >= 0 (product c/a <= 0); both formulas cancellation-free.
    r_concave = torch.where(
        b >= 0, (b + s) / (-2.0 * torch.where(concave, a, -1.0)), 2.0 * c / (s - b)
    )
    # a >= 0, b < 0, disc >= 0: the smaller positive root.
    r_convex = 2.0 * c / (s - b)
    out = torch.where(concave, r_concave, torch.where((b < 0) & (disc >= 0), r_convex, inf))
    out = torch.where(c < 0, torch.zeros_like(c), out)
    return torch.where(torch.isnan(out), torch.zeros_like(c), out).clamp_min(0.0)


def check_eta(owner: str, eta: float) -> float:
    """Validate a CBF rate :math:`\\eta \\in (0, 1]` and return it as ``float``."""
    if isinstance(eta, bool) or not isinstance(eta, (int, float)) or not math.isfinite(eta):
        raise ValueError(f"{owner}.eta={eta!r}: must be a number in (0, 1]")
    if not 0.0 < eta <= 1.0:
        raise ValueError(f"{owner}.eta={eta!r}: must be in (0, 1] (paper eq. 3)")
    return float(eta)


def check_positive(owner: str, name: str, value: float, *, allow_zero: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"{owner}.{name}={value!r}: must be a finite number")
    if value < 0 or (value == 0 and not allow_zero):
        kind = "non-negative" if allow_zero else "positive"
        raise ValueError(f"{owner}.{name}={value!r}: must be {kind}")
    return float(value)


class PairIndex:
    """Index tensors of the unordered agent pairs ``i < j`` for ``n`` agents.

    Attributes:
        i, j: ``[P]`` int64, the pairs in row-major order ``(0,1), (0,2), ..., (N-2,N-1)``.
        incidence: ``[P, N]`` float, ``+1`` at ``i``, ``-1`` at ``j`` (``u_i - u_j = D u``).
        slot_pair: ``[N, N-1]`` int64, for agent ``a`` and its ``s``-th other agent, the pair.
        slot_sign: ``[N, N-1]`` float, ``+1`` if ``a`` is the pair's ``i``, else ``-1``.
        slot_other: ``[N, N-1]`` int64, the other agent of that pair.
        third_ik, third_jk: ``[P, N-2]`` int64, for pair ``(i, j)`` and every third agent
            ``k``, the pairs ``(i, k)`` and ``(j, k)`` (triangles, Definition 1 / Remark 2).
    """

    def __init__(self, n: int, device: torch.device | str | None = None, dtype=torch.float64):
        self.n = int(n)
        ii, jj = torch.triu_indices(n, n, offset=1, device=device)
        self.i, self.j = ii.contiguous(), jj.contiguous()
        P = self.i.numel()
        inc = torch.zeros(P, n, dtype=dtype, device=device)
        ar = torch.arange(P, device=device)
        inc[ar, self.i] = 1.0
        inc[ar, self.j] = -1.0
        self.incidence = inc
        pair_id = torch.full((n, n), -1, dtype=torch.long, device=device)
        pair_id[self.i, self.j] = ar
        pair_id[self.j, self.i] = ar
        others = torch.tensor(
            [[b for b in range(n) if b != a] for a in range(n)], dtype=torch.long, device=device
        ).reshape(n, max(n - 1, 0))
        rows = torch.arange(n, device=device).unsqueeze(-1).expand_as(others)
        self.slot_other = others
        self.slot_pair = pair_id[rows, others] if n > 1 else others
        self.slot_sign = torch.where(rows < others, 1.0, -1.0).to(dtype)
        tri_ik, tri_jk = [], []
        for a, b in zip(self.i.tolist(), self.j.tolist()):
            ks = [k for k in range(n) if k not in (a, b)]
            tri_ik.append([int(pair_id[a, k]) for k in ks])
            tri_jk.append([int(pair_id[b, k]) for k in ks])
        self.third_ik = torch.tensor(tri_ik, dtype=torch.long, device=device).reshape(
            P, max(n - 2, 0)
        )
        self.third_jk = torch.tensor(tri_jk, dtype=torch.long, device=device).reshape(
            P, max(n - 2, 0)
        )

    @property
    def n_pairs(self) -> int:
        return self.i.numel()

    def tensors(self) -> dict[str, Tensor]:
        return {
            "i": self.i,
            "j": self.j,
            "incidence": self.incidence,
            "slot_pair": self.slot_pair,
            "slot_sign": self.slot_sign,
            "slot_other": self.slot_other,
            "third_ik": self.third_ik,
            "third_jk": self.third_jk,
        }

    @classmethod
    def from_tensors(cls, n: int, tensors: dict[str, Tensor]) -> PairIndex:
        self = cls.__new__(cls)
        self.n = int(n)
        for k, v in tensors.items():
            setattr(self, k, v)
        return self


_PAIR_CACHE: dict[tuple[int, str, torch.dtype], PairIndex] = {}


def _pair_index(n: int, device: torch.device, dtype: torch.dtype) -> PairIndex:
    key = (n, str(device), dtype)
    if key not in _PAIR_CACHE:
        _PAIR_CACHE[key] = PairIndex(n, device=device, dtype=dtype)
    return _PAIR_CACHE[key]


@dataclass
class ShieldState:
    """The batched state one shield step reads (all ``float64`` by default).

    Args:
        position: ``[B, N, 2]`` true positions :math:`x_i` [m].
        velocity: ``[B, N, 2]`` velocities :math:`v_i` [m/s].
        obstacles: ``[B, K, 2]`` obstacle centres (``K`` may be 0; non-finite rows are
            absent obstacles).
        dynamics: the :class:`~safe_coverage.shield.dynamics.DoubleIntegrator`.
        nominal: ``[B, N, 2]`` the (finite) nominal action, or ``None``.
        pairs: the :class:`PairIndex` for ``N`` (built and cached if ``None``).
        reach: ``[B, N]`` (or a float) bound on ``||u_i - u_stop_i||`` that every point
            satisfying the QP rows obeys (the shield sets it from the builders'
            :meth:`ConstraintBuilder.reach`); ``None``: unbounded.

    Attributes:
        xi: ``[B, N, 2]`` velocity-compensated positions (eq. 13).
        u_stop: ``[B, N, 2]`` the stop action ``-v / dt``.
        cache: per-step memo for builders (tensors with a leading batch dim).

    Examples:
        >>> import torch
        >>> from safe_coverage.shield.dynamics import DoubleIntegrator
        >>> s = ShieldState(torch.rand(8, 4, 2), torch.zeros(8, 4, 2), torch.zeros(8, 0, 2),
        ...                 DoubleIntegrator(0.5, 1.0, 2.0))
        >>> s.pair_diff.shape  # xi_i - xi_j for the 6 pairs i < j
        torch.Size([8, 6, 2])
    """

    position: Tensor
    velocity: Tensor
    obstacles: Tensor
    dynamics: DoubleIntegrator
    nominal: Tensor | None = None
    pairs: PairIndex | None = None
    reach: Tensor | float | None = None
    cache: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.position.dim() != 3 or self.position.shape[-1] != 2:
            raise ValueError(
                f"ShieldState.position must be [B, N, 2], got {tuple(self.position.shape)}"
            )
        if self.velocity.shape != self.position.shape:
            raise ValueError(
                f"ShieldState.velocity must have the shape of position {tuple(self.position.shape)}, "
                f"got {tuple(self.velocity.shape)}"
            )
        if (
            self.obstacles.dim() != 3
            or self.obstacles.shape[-1] != 2
            or (self.obstacles.shape[0] != self.position.shape[0])
        ):
            raise ValueError(
                f"ShieldState.obstacles must be [B, K, 2] with B={self.position.shape[0]}, "
                f"got {tuple(self.obstacles.shape)}"
            )
        if self.pairs is None:
            self.pairs = _pair_index(self.n_agents, self.position.device, self.position.dtype)
        self.dt = self.dynamics.dt
        self.dt2 = self.dynamics.dt * self.dynamics.dt
        self.xi = self.dynamics.compensated(self.position, self.velocity)
        self.u_stop = self.dynamics.stop_action(self.velocity)

    # --- sizes -------------------------------------------------------------------------
    @property
    def batch_size(self) -> int:
        return self.position.shape[0]

    @property
    def n_agents(self) -> int:
        return self.position.shape[1]

    @property
    def n_obstacles(self) -> int:
        return self.obstacles.shape[1]

    @property
    def dtype(self) -> torch.dtype:
        return self.position.dtype

    @property
    def device(self) -> torch.device:
        return self.position.device

    # --- prediction ----------------------------------------------------------------------
    def predict(self, u: Tensor) -> Tensor:
        """:math:`\\xi_{k+1}(u)`, ``[B, N, 2]``."""
        return self.dynamics.predict(self.xi, self.velocity, u)

    def pairwise(self, z: Tensor) -> Tensor:
        """``z_i - z_j`` for every pair ``i < j``: ``[B, N, 2] -> [B, P, 2]``."""
        return z.index_select(1, self.pairs.i) - z.index_select(1, self.pairs.j)

    def to_slots(self, values: Tensor) -> Tensor:
        """Pair values ``[B, P, ...]`` per agent and other agent: ``[B, N, N-1, ...]``.

        Slot ``(a, s)`` holds the value of the pair of ``a`` and its ``s``-th other agent
        (:attr:`PairIndex.slot_pair`); signs are not applied.
        """
        N = self.n_agents
        out = values.index_select(1, self.pairs.slot_pair.reshape(-1))
        return out.reshape(values.shape[0], N, N - 1, *values.shape[2:])

    @property
    def slot_diff(self) -> Tensor:
        """:math:`\\xi_a - \\xi_o` for every agent ``a`` and other agent ``o``, ``[B, N, N-1, 2]``."""

        def build() -> Tensor:
            B, N = self.batch_size, self.n_agents
            other = self.xi.index_select(1, self.pairs.slot_other.reshape(-1))
            return self.xi.unsqueeze(2) - other.reshape(B, N, N - 1, 2)

        return self.memo("slot_diff", build)

    def reach_bound(self) -> Tensor | float:
        """:attr:`reach` as ``[B, N]`` tensor or ``math.inf`` when unbounded."""
        return math.inf if self.reach is None else self.reach

    def memo(self, key: str, fn):
        """``fn()`` computed once per step and cached under ``key``."""
        value = self.cache.get(key)
        if value is None:
            value = fn()
            self.cache[key] = value
        return value

    @property
    def pair_diff(self) -> Tensor:
        """:math:`\\xi_{ij} = \\xi_i - \\xi_j`, ``[B, P, 2]``."""
        return self.memo("pair_diff", lambda: self.pairwise(self.xi))

    @property
    def pair_dist2(self) -> Tensor:
        """:math:`\\|\\xi_{ij}\\|^2`, ``[B, P]``."""
        return self.memo("pair_dist2", lambda: sqnorm(self.pair_diff))

    @property
    def pair_dist(self) -> Tensor:
        """:math:`\\|\\xi_{ij}\\|`, ``[B, P]``."""
        return self.memo("pair_dist", lambda: self.pair_dist2.sqrt())

    @property
    def dist2(self) -> Tensor:
        """:math:`\\|\\xi_i - \\xi_j\\|^2` as a full ``[B, N, N]`` matrix (diagonal 0)."""

        def full() -> Tensor:
            B, N = self.batch_size, self.n_agents
            out = self.xi.new_zeros(B, N, N)
            out[:, self.pairs.i, self.pairs.j] = self.pair_dist2
            out[:, self.pairs.j, self.pairs.i] = self.pair_dist2
            return out

        return self.memo("dist2", full)

    def pairs_to_matrix(self, values: Tensor, fill=0) -> Tensor:
        """Scatter ``[B, P]`` pair values into a symmetric ``[B, N, N]`` matrix."""
        B, N = values.shape[0], self.n_agents
        out = values.new_full((B, N, N), fill)
        out[:, self.pairs.i, self.pairs.j] = values
        out[:, self.pairs.j, self.pairs.i] = values
        return out


@dataclass
class Rows:
    """Linear inequalities ``g . u <= h`` of one builder (see the module docstring).

    Attributes:
        g: ``[B, N, r, 2]`` (``coupling="agent"``: acts on ``u_i``) or ``[B, P, r, 2]``
            (``coupling="pair"``: acts on ``u_i - u_j``).
        h: ``[B, N, r]`` / ``[B, P, r]`` right-hand sides.
        mask: bool, same shape as ``h``; ``True`` where the row is active.
        coupling: ``"agent"`` or ``"pair"``.
        norm: optional hint, ``||g||`` per row (a float, or a tensor broadcastable to
            ``h``), when the builder knows it cheaply; ``None``: unknown (computed).

    A ``Rows`` unpacks as ``g, h, mask = rows``.
    """

    g: Tensor
    h: Tensor
    mask: Tensor
    coupling: str
    norm: Tensor | float | None = None

    def __iter__(self):
        return iter((self.g, self.h, self.mask))

    def __post_init__(self) -> None:
        if self.coupling not in ("agent", "pair"):
            raise ValueError(f"Rows.coupling={self.coupling!r}; accepted values: 'agent', 'pair'")
        if self.g.dim() != 4 or self.g.shape[-1] != 2 or self.g.shape[:-1] != self.h.shape:
            raise ValueError(
                f"Rows.g must be [B, N|P, r, 2] matching h {tuple(self.h.shape)}, got {tuple(self.g.shape)}"
            )
        if self.mask.shape != self.h.shape or self.mask.dtype != torch.bool:
            raise ValueError(f"Rows.mask must be a bool tensor of shape {tuple(self.h.shape)}")


def unit_rows(g: Tensor, h: Tensor, norm: Tensor | float | None, scale: float = 1.0):
    """``(g / ||g||, h / ||g||) * scale`` using the ``norm`` hint of :class:`Rows` when known."""
    if norm is None:
        inv = torch.rsqrt(clamp_tiny(sqnorm(g)))
    elif isinstance(norm, Tensor):
        inv = 1.0 / clamp_tiny(norm)
    else:
        if norm * 1.0 == 1.0 and scale == 1.0:
            return g, h
        return g * (scale / norm), h * (scale / norm)
    if scale != 1.0:
        inv = inv * scale
    inv = inv.expand_as(h) if inv.shape != h.shape else inv
    return g * inv.unsqueeze(-1), h * inv


class ConstraintBuilder(nn.Module):
    """Base class of a family of discrete-time CBF conditions (see the module docstring).

    Subclasses set :attr:`name` and :attr:`coupling` and implement :meth:`linearize` and
    :meth:`margin`. Tensors a builder owns are registered buffers (they move with
    ``.to(device)``).

    Keyword Args:
        eta: the CBF rate :math:`\\eta \\in (0, 1]` of eq. (3) (``1`` lets the barrier
            reach 0 in one step; smaller values approach the boundary geometrically).
    """

    #: Registry-style name, used in error messages and per-builder diagnostics.
    name: ClassVar[str] = "constraint"
    #: ``"agent"``: each condition involves one agent; ``"pair"``: a pair ``i < j``.
    coupling: ClassVar[str] = "agent"
    #: Whether the exact margin is convex in ``u`` (then the linearisation at the stop
    #: action is conservative, and, for pairwise builders, splitting each linear row in
    #: halves is a valid decentralized certificate).
    convex: ClassVar[bool] = False
    #: Whether the condition is a barrier with rate eta (False for plain bounds).
    uses_eta: ClassVar[bool] = True

    def __init__(self, *, eta: float = 0.5) -> None:
        super().__init__()
        self.eta = check_eta(type(self).__name__, eta) if self.uses_eta else 1.0

    # --- the two things a builder must provide ----------------------------------------------
    def linearize(self, state: ShieldState) -> Rows:
        """Linear rows ``g . u <= h`` (expansion of :meth:`margin` at ``state.u_stop``)."""
        raise NotImplementedError(f"{type(self).__name__} must implement linearize(state)")

    def margin(self, state: ShieldState, u: Tensor) -> Tensor:
        """Exact condition values at ``u [B, N, 2]``: ``[B, N, c]`` or ``[B, P, c]``, ``+inf`` inactive."""
        raise NotImplementedError(f"{type(self).__name__} must implement margin(state, u)")

    def rows(self, state: ShieldState) -> Rows:
        """:meth:`linearize`, computed once per step (memoised on ``state``)."""
        return state.memo(f"rows/{id(self)}", lambda: self.linearize(state))

    def stop_rows(self, state: ShieldState) -> Rows:
        """The rows in stop-action form (memoised): ``g . delta <= h`` with ``delta = u - u_stop``.

        Agent rows act on ``delta_i``, pair rows on ``delta_i - delta_j``; ``h`` is the
        slack at the stop action. Default: from :meth:`rows`. The built-in builders
        compute this form directly and derive :meth:`linearize` from it.
        """

        def build() -> Rows:
            rows = self.rows(state)
            du = state.u_stop if rows.coupling == "agent" else state.pairwise(state.u_stop)
            h = rows.h - dot(rows.g, du.unsqueeze(-2))
            return Rows(rows.g, h, rows.mask, rows.coupling, rows.norm)

        return state.memo(f"stop_rows/{id(self)}", build)

    def joint_rows(self, state: ShieldState) -> Rows:
        """:meth:`stop_rows` normalised for the joint QP (memoised).

        Agent rows get ``||g|| = 1``, pair rows ``||g|| = 1/sqrt(2)`` (unit norm over the
        joint input ``(delta_i, delta_j)``); ``h`` is scaled alike.
        """

        def build() -> Rows:
            rows = self.stop_rows(state)
            scale = 1.0 if rows.coupling == "agent" else 1.0 / math.sqrt(2.0)
            g, h = unit_rows(rows.g, rows.h, rows.norm, scale)
            return Rows(g, h, rows.mask, rows.coupling, scale)

        return state.memo(f"joint_rows/{id(self)}", build)

    @staticmethod
    def u_form(state: ShieldState, rows: Rows) -> Rows:
        """Stop-action-form rows (:meth:`stop_rows`) as rows ``g . u <= h`` in ``u``."""
        du = state.u_stop if rows.coupling == "agent" else state.pairwise(state.u_stop)
        h = rows.h + dot(rows.g, du.unsqueeze(-2))
        return Rows(rows.g, h, rows.mask, rows.coupling, rows.norm)

    # --- optional -------------------------------------------------------------------------
    def quadratic(self, state: ShieldState, direction: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Coefficients of :math:`m(u_{stop} + \\alpha\\, d) = a\\alpha^2 + b\\alpha + c`.

        Args:
            state: the step's state.
            direction: ``d``, ``[B, N, 2]``.

        Returns:
            ``(a, b, c)``, each shaped like :meth:`margin`'s output; inactive entries are
            ``(0, 0, +inf)``. The default interpolates three calls of :meth:`margin`
            (exact for conditions quadratic in ``u``); builders override it analytically.
        """
        m0 = self.margin(state, state.u_stop)
        mh = self.margin(state, state.u_stop + 0.5 * direction)
        m1 = self.margin(state, state.u_stop + direction)
        inactive = torch.isinf(m0)
        a = 2 * m1 - 4 * mh + 2 * m0
        b = 4 * mh - m1 - 3 * m0
        zero = torch.zeros_like(m0)
        return torch.where(inactive, zero, a), torch.where(inactive, zero, b), m0

    def joint_requirement(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """Joint mode only: the largest ``alpha' <= alpha`` ``[B]`` at which a global
        requirement beyond the per-row conditions holds along ``u_stop + alpha' d``
        (e.g. graph connectivity). Default: no extra requirement, returns ``alpha``."""
        return alpha

    def requirement_holds(self, state: ShieldState, direction: Tensor, alpha: Tensor) -> Tensor:
        """Joint mode: ``[B]`` bool, :meth:`joint_requirement` holds at ``alpha`` itself.

        Default: ``joint_requirement(...) >= alpha``; builders override it when the check
        is cheaper than the largest admissible ``alpha`` (the shield's pass-through test).
        """
        return self.joint_requirement(state, direction, alpha) >= alpha

    def reach(self, state: ShieldState) -> Tensor | float | None:
        """Bound on ``||u_i - u_stop_i||`` that every point satisfying this builder's rows obeys.

        Returns ``[B, N]``, a float, or ``None`` (the rows do not bound it: default). The
        shield passes the smallest bound of its builders to the others as
        :attr:`ShieldState.reach`; a builder may use it to make its rows conservative
        only where the QP can reach (the connectivity builder's chord fan). It must hold
        for *any* point satisfying the rows, as the QP's answer is only known to satisfy
        the rows.
        """
        return None

    def local_margin(self, state: ShieldState, u: Tensor) -> Tensor:
        """Decentralized certificate of agent ``i``, ``[B, N, c]`` (depends on ``u_i`` only).

        Agent builders: their :meth:`margin`. Convex pairwise builders: the linear rows
        split in halves (shared responsibility), each of which is sufficient for the
        exact pairwise condition once both agents satisfy theirs. Non-convex pairwise
        builders must override this.
        """
        if self.coupling == "agent":
            return self.margin(state, u)
        if not self.convex:
            raise NotImplementedError(
                f"{type(self).__name__} is a non-convex pairwise builder: it must implement "
                "local_margin(state, u) for decentralized mode"
            )
        g, slack, mask = self._local_split(state, 0.5, unit=False)
        val = slack - dot(g, (u - state.u_stop).unsqueeze(-2))
        return torch.where(mask, val, torch.full_like(val, math.inf))

    def local_quadratic(
        self, state: ShieldState, direction: Tensor
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Coefficients of :meth:`local_margin` along ``u_stop + alpha * direction``."""
        if self.coupling == "agent":
            return self.quadratic(state, direction)
        if type(self).local_margin is not ConstraintBuilder.local_margin:
            m0 = self.local_margin(state, state.u_stop)
            mh = self.local_margin(state, state.u_stop + 0.5 * direction)
            m1 = self.local_margin(state, state.u_stop + direction)
            inactive = torch.isinf(m0)
            zero = torch.zeros_like(m0)
            a = torch.where(inactive, zero, 2 * m1 - 4 * mh + 2 * m0)
            b = torch.where(inactive, zero, 4 * mh - m1 - 3 * m0)
            return a, b, m0
        g, slack, mask = self._local_split(state, 0.5, unit=False)
        b = -dot(g, direction.unsqueeze(-2))
        inf = torch.full_like(slack, math.inf)
        zero = torch.zeros_like(slack)
        return zero, torch.where(mask, b, zero), torch.where(mask, slack, inf)

    # --- derived: the rows each agent takes in decentralized mode ----------------------------
    def local_rows(self, state: ShieldState, share: float = 0.5) -> Rows:
        """Per-agent unit rows in stop-action form ``g . (u_i - u_stop_i) <= h`` (memoised).

        Returns:
            :class:`Rows` with ``g [B, N, r', 2]`` (``||g|| = 1``), ``h`` and ``mask``
            ``[B, N, r']``, ``coupling="agent"`` (unpacks as ``g, h, mask``). Agent rows
            are passed through; a pair row ``g . (d_i - d_j) <= s`` becomes
            ``g . d_i <= s/2`` for ``i`` and ``-g . d_j <= s/2`` for ``j`` (each takes
            half the required change; together they imply the pair row).
        """
        return self._local_split(state, share, unit=True)

    def _local_split(self, state: ShieldState, share: float, unit: bool) -> Rows:
        """:meth:`local_rows`; ``unit=False`` keeps the builder's scale (barrier units)."""

        def build() -> Rows:
            rows = self.stop_rows(state)
            if rows.coupling == "agent":
                if not unit:
                    return rows
                g, h = unit_rows(rows.g, rows.h, rows.norm)
                return Rows(g, h, rows.mask, "agent", 1.0)
            pairs = state.pairs
            B, N = rows.h.shape[0], state.n_agents
            sign = pairs.slot_sign.to(rows.g.dtype).reshape(1, N, N - 1, 1)
            norm = rows.norm
            if not unit:
                scale = sign.unsqueeze(-1)
                h = share * state.to_slots(rows.h)
                norm_out = None if norm is None else norm
            else:
                if norm is None:
                    inv = torch.rsqrt(clamp_tiny(sqnorm(rows.g)))
                elif isinstance(norm, Tensor):
                    inv = (1.0 / clamp_tiny(norm)).expand_as(rows.h)
                else:
                    inv = torch.full_like(rows.h, 1.0 / norm)
                inv = state.to_slots(inv)  # [B, N, N-1, r]
                scale = (sign * inv).unsqueeze(-1)
                h = state.to_slots(rows.h) * (share * inv)
                norm_out = 1.0
            g = state.to_slots(rows.g) * scale  # [B, N, N-1, r, 2]
            m = state.to_slots(rows.mask)
            if isinstance(norm_out, Tensor):
                norm_out = state.to_slots(norm_out.expand_as(rows.h)).reshape(B, N, -1)
            return Rows(
                g.reshape(B, N, -1, 2), h.reshape(B, N, -1), m.reshape(B, N, -1), "agent", norm_out
            )

        return state.memo(f"local_split/{id(self)}/{share}/{unit}", build)

    def extra_repr(self) -> str:
        return f"eta={self.eta}" if self.uses_eta else ""
