"""The CBF shield as a TorchRL transform (paper Section IV-C, eq. 17-23).

Per step, for every environment of the batch:

1. **Pass-through**: if the nominal action already satisfies every exact condition
   (and, in joint mode, keeps the predicted communication graph connected), it is
   executed unchanged (bit-exact) and no QP is solved.
2. **Build** (:mod:`safe_coverage.shield.constraints`): linear rows at the stop action.
3. **Solve** the projection QP with the chosen backend
   (:func:`safe_coverage.shield.backends.get_backend`):

   .. math::

       u^\\star = \\arg\\min_u \\|u - \\tilde u\\|^2 \\quad \\text{s.t.} \\quad G u \\le h .

   ``mode="joint"``: one QP per environment over all ``2N`` inputs. ``mode="decentralized"``:
   one 2-variable QP per agent, pairwise rows split by shared responsibility.
4. **Certify** (:mod:`safe_coverage.shield.certificate`): check the exact conditions and
   pull back towards the stop action where needed.

Where the outputs land (the TorchRL rollout of a ``TransformedEnv(env, CBFShield(...))``):

- ``("agents", "action")`` -- the policy's nominal action, untouched (root).
- ``("next", "agents", "action_safe")`` -- the action the env executed at this step.
- ``("next", "agents", "shield_correction")`` -- ``||u_safe - u_nominal||`` per agent.
- ``("next", "agents", "shield_intervened")`` -- bool per agent.
- ``("next", "shield_fallback")`` -- bool per env: the certificate pulled the QP's
  answer back (or the QP was unsolved, the nominal non-finite, the state unsafe).

They are observation keys: like every ``"next"`` entry, ``step_mdp`` copies them to the
root of the following step, so the *root* entries of step ``t`` describe step ``t-1``
(zeros/False after a reset), while ``("next", ...)`` of step ``t`` is aligned with step
``t``'s ``("agents", "action")``.
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_coverage.shield import certificate as cert
from safe_coverage.shield.backends.native import NMAX as NATIVE_NMAX
from safe_coverage.shield.backends.native import NativeBackend, native_compact
from safe_coverage.shield.backends.planar import planar_init, planar_step
from safe_coverage.shield.backends.torch_backend import (
    TorchBackend,
    das_init,
    das_step,
    dual_active_set,
    planar_run,
)
from safe_coverage.shield.constraints import (
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    InputBound,
    ObstacleBuilder,
    PairIndex,
    ShieldState,
    VelocityLimit,
)
from safe_coverage.shield.constraints.base import Rows, dot, sqnorm, unit_rows
from safe_coverage.shield.constraints.boundary import BoundaryBuilder
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.qp import QPProblem, QPStatus, true_first

__all__ = ["CBFShield", "ShieldOutput", "MODES"]

MODES = ("joint", "decentralized")

_CONFIG_FIELDS = (
    "dt",
    "v_max",
    "u_max",
    "uav_radius",
    "comm_radius",
    "near_radius",
    "obstacle_safe_distance",
    "sensing_radius",
    "area_size",
    "n_agents",
)


@dataclass
class ShieldOutput:
    """What :meth:`CBFShield.filter` returns (leading dims as the input's).

    Attributes:
        action: ``[..., N, 2]`` the executed (safe) action, in the nominal's dtype.
        correction: ``[..., N, 1]`` ``||action - nominal||`` (non-finite nominal
            entries count as 0).
        intervened: ``[..., N, 1]`` bool, ``correction > intervention_tol`` or a
            non-finite nominal.
        fallback: ``[..., 1]`` bool, the certificate had to act (see module docstring).
        info: diagnostics, flattened over the leading dims: ``pass_through`` (bool
            ``[B]`` joint / ``[B, N]`` decentralized), ``unsafe`` ``[B]``, ``alpha`` (the
            certificate's step, same shape as ``pass_through``), ``n_qp`` (problems
            needing a solve), ``qp_solves`` / ``qp_calls`` / ``qp_rows`` (constraint
            generation), ``qp_unsolved``, ``solve_time`` (inside the backend), ``time``,
            and the stages ``time_build`` (nominal check and rows), ``time_qp`` (the QP
            stage, backend included) and ``time_certify`` [s]; decentralized also
            ``fallback_agent`` ``[B, N]``.
    """

    action: Tensor
    correction: Tensor
    intervened: Tensor
    fallback: Tensor
    info: dict[str, Any] = field(default_factory=dict)


def _sibling(key: NestedKey, name: str) -> NestedKey:
    key = unravel_key(key)
    return (*key[:-1], name) if isinstance(key, tuple) else name


def _key_list(spec) -> list:
    return [unravel_key(k) for k in spec.keys(True, True)]


#: The planar solver's state entries (:func:`~safe_coverage.shield.backends.planar.planar_init`).
_PLANAR_KEYS = ("y", "i1", "i2", "k1", "k2", "done", "infeasible")


class CBFShield(Transform):
    """Discrete-time CBF safety filter on a (multi-agent) double-integrator action.

    Works in a :class:`~torchrl.envs.TransformedEnv` (also around or inside
    ``SerialEnv`` / ``ParallelEnv``), with collectors, for any batch size, on CPU and
    CUDA; tensors it owns are buffers. The shield reads the state from TensorDict keys
    and knows nothing about the task.

    Args:
        constraints: the :class:`~safe_coverage.shield.constraints.ConstraintBuilder` s.

    Keyword Args:
        dynamics: the :class:`~safe_coverage.shield.dynamics.DoubleIntegrator` (required).
        n_agents: ``N`` (required; index tensors of the pairs are built once).
        mode: ``"joint"`` (one QP per env over all ``2N`` inputs) or ``"decentralized"``
            (one 2-variable QP per agent, shared responsibility).
        backend: a registry name (``"torch"``, ``"daqp"``, ... see
            :func:`safe_coverage.shield.backends.get_backend`) or an object with
            ``.solve(QPProblem) -> QPSolution``.
        backend_settings: settings passed to the registry for a named backend.
        action_key: the nominal action ``[..., N, 2]``; also where the executed action
            is written for the wrapped env. Default ``("agents", "action")``.
        position_key / velocity_key: ``[..., N, 2]`` state keys.
        obstacle_key: ``[..., K, 2]`` obstacle centres (``K`` may be 0; non-finite rows
            are absent). ``None``: no obstacles. Only read if an obstacle builder is used.
        safe_action_key / correction_key / intervened_key: outputs, default siblings of
            ``action_key`` named ``action_safe``, ``shield_correction``,
            ``shield_intervened``.
        fallback_key: the per-env output, default ``"shield_fallback"``.
        reward_key: where the intervention penalty is added (``[..., N, 1]`` per agent,
            or ``[..., 1]`` for a shared reward).
        intervention_penalty: ``>= 0``; the reward gets ``- penalty * correction``. Off by
            default.
        qp_tightening: rows are tightened by this much (in units of ``u``, at most half
            their slack) so a backend's tolerance does not trip the certificate.
        unsafe_tol: a condition below ``-unsafe_tol`` at the stop action (a barrier
            ``h(xi_k) < 0``) marks the state unsafe: flagged, stop action, one warning.
            Within the tolerance (rounding of the env's state) the condition is certified
            as "does not decrease". ``None``: ``1e-9`` for a float64 state, ``1e-4`` for
            lower precision (barrier units, m^2).
        intervention_tol: ``shield_intervened`` is ``correction > intervention_tol``.
        generation_rounds: rounds of constraint generation before the QP is solved with
            every (non-redundant) row: first only the rows the nominal violates, then
            those the answer violates. Exact; ``0`` solves with every row at once. (The
            decentralized ``torch`` path needs none: its planar method only ever looks
            at the most violated row.)
        dtype: the internal computing dtype; only ``torch.float64`` is accepted (see
            ``docs/shield.md``: float32 computing made ~30% of random-action steps fall
            back). Inputs of any float dtype are converted; the action keeps its dtype.
        compile: run the pure build stage (and, in decentralized mode, the certify
            stage) through :func:`torch.compile`, lazily on the first call and cached per
            shield, and with ``backend="torch"`` the backend's kernels too (unless
            ``backend_settings`` says ``compile``). In decentralized mode with the
            ``torch`` backend (``method`` ``"auto"`` or ``"planar"``) the per-agent QPs
            are solved by the planar working-set method
            (:func:`~safe_coverage.shield.backends.torch_backend.planar_projection`):
            compiled, the build, its first five steps and the certificate are one graph,
            and the few problems still running continue outside it before a second graph
            certifies (eager: all steps outside, with compaction). Otherwise the QP
            stage's bookkeeping stays
            eager, and so does the joint certificate (its
            graph-bottleneck search runs only where the predicted graph disconnects,
            which a branch-free compiled graph cannot skip). If compilation fails the
            shield warns once and runs eager. Compiling takes tens of seconds on a CPU
            (once per batch-size regime); outputs equal the eager ones up to
            floating-point reassociation.

    Examples:
        >>> from safe_coverage.shield import CBFShield, DoubleIntegrator
        >>> from safe_coverage.shield.constraints import CollisionBuilder, VelocityLimit
        >>> shield = CBFShield(
        ...     [CollisionBuilder(0.2), VelocityLimit(1.0)],
        ...     dynamics=DoubleIntegrator(dt=0.5, v_max=1.0, u_max=2.0), n_agents=4,
        ...     backend=my_backend,  # doctest: +SKIP
        ... )
        >>> env = TransformedEnv(base_env, shield)  # doctest: +SKIP
        >>> td = env.rollout(10)  # doctest: +SKIP
        >>> td["agents", "action"].shape, td["next", "agents", "action_safe"].shape  # doctest: +SKIP
        (torch.Size([B, 10, 4, 2]), torch.Size([B, 10, 4, 2]))
        >>> td["next", "shield_fallback"].shape  # doctest: +SKIP
        torch.Size([B, 10, 1])
    """

    invertible = True

    def __init__(
        self,
        constraints: Sequence[ConstraintBuilder],
        *,
        dynamics: DoubleIntegrator,
        n_agents: int,
        mode: str = "joint",
        backend: str | Any = "torch",
        backend_settings: Mapping[str, Any] | None = None,
        action_key: NestedKey = ("agents", "action"),
        position_key: NestedKey = ("agents", "position"),
        velocity_key: NestedKey = ("agents", "velocity"),
        obstacle_key: NestedKey | None = "obstacle_position",
        safe_action_key: NestedKey | None = None,
        correction_key: NestedKey | None = None,
        intervened_key: NestedKey | None = None,
        fallback_key: NestedKey = "shield_fallback",
        reward_key: NestedKey = ("agents", "reward"),
        intervention_penalty: float = 0.0,
        qp_tightening: float = 1e-9,
        unsafe_tol: float | None = None,
        intervention_tol: float = 1e-9,
        generation_rounds: int = 1,
        dtype: torch.dtype = torch.float64,
        compile: bool = False,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"CBFShield(mode={mode!r}); accepted values: {list(MODES)}")
        if not isinstance(dynamics, DoubleIntegrator):
            raise TypeError(
                f"CBFShield(dynamics=...) must be a DoubleIntegrator, got {type(dynamics).__name__}"
            )
        if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 1:
            raise ValueError(f"CBFShield(n_agents={n_agents!r}): must be a positive integer")
        constraints = list(constraints)
        for k, c in enumerate(constraints):
            if not isinstance(c, ConstraintBuilder):
                raise TypeError(
                    f"CBFShield(constraints[{k}]) must be a ConstraintBuilder, got {type(c).__name__}"
                )
            if (
                mode == "decentralized"
                and c.coupling == "pair"
                and not c.convex
                and (type(c).local_margin is ConstraintBuilder.local_margin)
            ):
                raise ValueError(
                    f"CBFShield(mode='decentralized'): constraint {c.name!r} ({type(c).__name__}) is a "
                    "non-convex pairwise builder without local_margin(); implement it or use mode='joint'"
                )
        for name, value in (
            ("intervention_penalty", intervention_penalty),
            ("qp_tightening", qp_tightening),
            ("unsafe_tol", 0.0 if unsafe_tol is None else unsafe_tol),
            ("intervention_tol", intervention_tol),
        ):
            if (
                isinstance(value, bool)
                or not isinstance(value, (int, float))
                or not (math.isfinite(value) and value >= 0)
            ):
                raise ValueError(f"CBFShield({name}={value!r}): must be a finite number >= 0")
        if dtype != torch.float64:
            raise ValueError(
                f"CBFShield(dtype={dtype!r}): the computing dtype must be torch.float64 (float32 "
                "states and actions are accepted and converted; computing in float32 left "
                "tolerance-level misses that sent ~30% of random-action steps to the fallback)"
            )
        action_key = unravel_key(action_key)
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        self.constraints = torch.nn.ModuleList(constraints)
        self.dynamics = dynamics
        self.n_agents = n_agents
        self.mode = mode
        self.action_key = action_key
        self.position_key = unravel_key(position_key)
        self.velocity_key = unravel_key(velocity_key)
        self.obstacle_key = None if obstacle_key is None else unravel_key(obstacle_key)
        self.safe_action_key = unravel_key(safe_action_key or _sibling(action_key, "action_safe"))
        self.correction_key = unravel_key(
            correction_key or _sibling(action_key, "shield_correction")
        )
        self.intervened_key = unravel_key(
            intervened_key or _sibling(action_key, "shield_intervened")
        )
        self.fallback_key = unravel_key(fallback_key)
        self.reward_key = unravel_key(reward_key)
        outs = [self.safe_action_key, self.correction_key, self.intervened_key, self.fallback_key]
        if len(set(outs)) != 4 or action_key in outs:
            raise ValueError(
                f"CBFShield output keys must be distinct from each other and from action_key, got {outs}"
            )
        self.intervention_penalty = float(intervention_penalty)
        self.qp_tightening = float(qp_tightening)
        self.unsafe_tol = None if unsafe_tol is None else float(unsafe_tol)
        self._tol = 1e-9
        self.intervention_tol = float(intervention_tol)
        if (
            isinstance(generation_rounds, bool)
            or not isinstance(generation_rounds, int)
            or generation_rounds < 0
        ):
            raise ValueError(
                f"CBFShield(generation_rounds={generation_rounds!r}): must be an integer >= 0"
            )
        self.generation_rounds = generation_rounds
        self.compute_dtype = dtype
        if compile and backend == "torch" and "compile" not in (backend_settings or {}):
            # compile the torch backend's kernels too (active-set step, enumeration chunk)
            backend_settings = {**(backend_settings or {}), "compile": True}
        self.backend_name, self.backend = self._resolve_backend(backend, backend_settings)
        # decentralized + the torch backend: the planar working-set solver, fused into the
        # build graph when compiled (docs/shield.md, "the planar solver and one graph")
        self._planar = (
            mode == "decentralized"
            and isinstance(self.backend, TorchBackend)
            and self.backend.settings["method"] in ("auto", "planar")
        )
        # joint + the torch backend (its active set) + compile: the first active-set
        # steps run inside the build graph, on every problem at fixed shapes
        self._joint_fused = (
            mode == "joint"
            and bool(compile)
            and isinstance(self.backend, TorchBackend)
            and self.backend.settings["method"] in ("auto", "active-set")
            and self.backend.settings["ipm_dtype"] == "float64"
        )
        # joint + the native backend: its C kernel on the compact rows (never made dense),
        # each problem to its own end (docs/shield.md, "the native joint solve")
        self._joint_native = mode == "joint" and isinstance(self.backend, NativeBackend)
        if self._joint_native and 2 * n_agents > NATIVE_NMAX:
            raise ValueError(
                f"CBFShield: backend='native' solves the joint QP over 2 * n_agents inputs, at most "
                f"{NATIVE_NMAX} (n_agents <= {NATIVE_NMAX // 2}); got n_agents={n_agents}"
            )
        if self._planar or self._joint_fused or self._joint_native:
            ft = self.backend.settings["feas_tol"]
            self._fused_feas_tol = 1e-9 if ft is None else float(ft)
        self._needs_obstacles = self.obstacle_key is not None and any(
            isinstance(c, ObstacleBuilder) or getattr(c, "reads_obstacles", False)
            for c in constraints
        )
        pairs = PairIndex(n_agents, dtype=dtype)
        for k, v in pairs.tensors().items():
            self.register_buffer(f"_pairs_{k}", v)
        self.register_buffer("_eye_agents", torch.eye(n_agents, dtype=dtype))
        self._action_dtype: torch.dtype | None = None
        self._warned: set[str] = set()
        self.compile = bool(compile)
        self._compiled: dict[str, Any] = {}
        self._compile_failed: dict[str, str] = {}
        self._layouts: dict[Any, tuple[Tensor, ...]] = {}
        conn = [c for c in constraints if isinstance(c, ConnectivityBuilder)]
        if (
            conn
            and dynamics.v_max
            > (conn[0].comm_radius - conn[0].near_radius) / (6 * dynamics.dt) + 1e-12
        ):
            warnings.warn(
                f"CBFShield: v_max={dynamics.v_max} breaks Lemma 2's bound v_max <= (R_c - R_eps)/(6 dt) = "
                f"{(conn[0].comm_radius - conn[0].near_radius) / (6 * dynamics.dt):g}; the critical-edge "
                "barrier is then not a sufficient proxy for connectivity (joint mode still checks the graph)",
                stacklevel=2,
            )

    def __getstate__(self) -> dict[str, Any]:
        # compiled stages are not picklable (ParallelEnv workers, deepcopy): recompiled lazily
        state = super().__getstate__()  # Transform's: resolves the weak container reference
        state["_compiled"] = {}
        return state

    # ------------------------------------------------------------------------------------
    # construction helpers
    # ------------------------------------------------------------------------------------
    @staticmethod
    def _resolve_backend(backend, settings):
        if isinstance(backend, str):
            try:
                from safe_coverage.shield.backends import get_backend
            except ImportError as err:  # the registry module failed to import
                raise ImportError(
                    f"CBFShield(backend={backend!r}) needs safe_coverage.shield.backends.get_backend, "
                    f"which failed to import: {err}"
                ) from err
            return backend, (
                get_backend(backend, **dict(settings)) if settings else get_backend(backend)
            )
        if settings:
            raise ValueError(
                "CBFShield(backend_settings=...) only applies to a backend given by name"
            )
        if not callable(getattr(backend, "solve", None)):
            raise TypeError(
                "CBFShield(backend=...) must be a registry name or an object with "
                f".solve(QPProblem) -> QPSolution, got {type(backend).__name__}"
            )
        return getattr(backend, "name", type(backend).__name__), backend

    @classmethod
    def for_env(
        cls,
        env,
        mode: str = "joint",
        backend: str | Any = "torch",
        *,
        eta: float | Mapping[str, float] = 0.5,
        boundary: bool = False,
        boundary_margin: float = 0.0,
        sides: int = 8,
        connectivity_edges: str = "critical",
        triangle_rule: bool = True,
        connectivity_linearization: str = "conservative",
        connectivity_chords: int = 1,
        safety_margin: float = 1e-3,
        **kwargs: Any,
    ) -> CBFShield:
        """The paper's shield built from ``env.config`` (duck-typed).

        Reads ``dt, v_max, u_max, uav_radius, comm_radius, near_radius,
        obstacle_safe_distance, sensing_radius, area_size, n_agents`` and builds:
        collision (eq. 19, neighbours within R_c), connectivity on critical edges
        (eq. 18, Definition 1, Remark 2), obstacles within R_s (eq. 20, if the env has
        the obstacle key), the speed limit and the acceleration bound, and optionally
        the keep-inside-the-area barrier.

        ``safety_margin`` [m] keeps the barriers that far inside the env's limits
        (collision at ``2 R_m + margin``, obstacles at ``R_o + margin``, connectivity at
        ``R_c - margin`` with neighbours still counted up to ``R_c``), so rounding of a
        float32 env state can never carry a pair across the env's own threshold.

        Args:
            env: an env with a ``config`` attribute (a ``TransformedEnv`` is unwrapped).
            mode: ``"joint"`` or ``"decentralized"``.
            backend: QP backend name or object.

        Keyword Args:
            eta: one rate for every barrier, or ``{builder name: eta}`` (names:
                ``collision``, ``connectivity``, ``obstacle``, ``boundary``; others keep 0.5).
            boundary: add :class:`BoundaryBuilder` for ``[0, area_size]^2``.
            boundary_margin: its wall distance [m].
            sides: polygon rows of the speed / acceleration discs in the QP.
            connectivity_edges: ``"critical"`` (paper), ``"all"`` or ``"mst"`` (the
                minimum spanning forest of the current graph).
            triangle_rule: Remark 2's edge selection.
            connectivity_linearization: ``"conservative"`` (chord fan, default) or
                ``"tangent"`` (the paper's); see :class:`ConnectivityBuilder`.
            connectivity_chords: chords per side of the conservative fan.
            **kwargs: any other :class:`CBFShield` keyword (keys, penalty, dtype, ...).

        Examples:
            >>> shield = CBFShield.for_env(env, mode="decentralized")  # doctest: +SKIP
            >>> env = TransformedEnv(env, shield)  # doctest: +SKIP
        """
        cfg = getattr(env, "config", None)
        probe = env
        while cfg is None and hasattr(probe, "base_env"):
            probe = probe.base_env
            cfg = getattr(probe, "config", None)
        if cfg is None:
            raise AttributeError(
                f"CBFShield.for_env: {type(env).__name__} has no `config`; it must expose "
                f"the fields {list(_CONFIG_FIELDS)} (or build the shield with the constructor)"
            )
        missing = [f for f in _CONFIG_FIELDS if not hasattr(cfg, f)]
        if missing:
            raise AttributeError(f"CBFShield.for_env: env.config lacks the field(s) {missing}")
        names = ("collision", "connectivity", "obstacle", "boundary")
        if isinstance(eta, Mapping):
            unknown = sorted(set(eta) - set(names))
            if unknown:
                raise ValueError(
                    f"CBFShield.for_env(eta=...) unknown builder name(s) {unknown}; accepted: {list(names)}"
                )
            etas = {n: float(eta.get(n, 0.5)) for n in names}
        else:
            etas = dict.fromkeys(names, eta)
        obstacle_key = kwargs.pop("obstacle_key", "obstacle_position")
        builders: list[ConstraintBuilder] = [
            CollisionBuilder(
                cfg.uav_radius + safety_margin / 2,
                neighbour_radius=cfg.comm_radius,
                eta=etas["collision"],
            ),
            ConnectivityBuilder(
                cfg.comm_radius - safety_margin,
                cfg.near_radius,
                neighbour_radius=cfg.comm_radius,
                edges=connectivity_edges,
                triangle_rule=triangle_rule,
                linearization=connectivity_linearization,
                chords=connectivity_chords,
                eta=etas["connectivity"],
            ),
        ]
        has_obstacles = False
        if obstacle_key is not None:
            try:
                has_obstacles = unravel_key(obstacle_key) in _key_list(env.observation_spec)
            except Exception:  # an env without specs: trust the config
                has_obstacles = getattr(cfg, "n_obstacles", 0) > 0
        if has_obstacles:
            builders.append(
                ObstacleBuilder(
                    cfg.obstacle_safe_distance + safety_margin,
                    sensing_radius=cfg.sensing_radius,
                    eta=etas["obstacle"],
                )
            )
        else:
            obstacle_key = None
        builders += [VelocityLimit(cfg.v_max, sides=sides), InputBound(cfg.u_max, sides=sides)]
        if boundary:
            builders.append(
                BoundaryBuilder(
                    (0.0, 0.0),
                    (cfg.area_size, cfg.area_size),
                    margin=boundary_margin,
                    eta=etas["boundary"],
                )
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the config already warned about Lemma 2
            shield = cls(
                builders,
                dynamics=DoubleIntegrator(cfg.dt, cfg.v_max, cfg.u_max),
                n_agents=cfg.n_agents,
                mode=mode,
                backend=backend,
                obstacle_key=obstacle_key,
                **kwargs,
            )
        device = getattr(env, "device", None)
        if device is not None:
            shield = shield.to(device)
        return shield

    # ------------------------------------------------------------------------------------
    # the tensor-level API
    # ------------------------------------------------------------------------------------
    def _pairs(self) -> PairIndex:
        names = (
            "i",
            "j",
            "incidence",
            "slot_pair",
            "slot_sign",
            "slot_other",
            "third_ik",
            "third_jk",
        )
        return PairIndex.from_tensors(
            self.n_agents, {k: getattr(self, f"_pairs_{k}") for k in names}
        )

    def _flatten(
        self, position: Tensor, velocity: Tensor, obstacles: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Validate the state, flatten the leading dims: ``x, v [B, N, 2]``, ``obs [B, K, 2]``."""
        N = self.n_agents
        if position.shape[-2:] != (N, 2):
            raise ValueError(
                f"CBFShield: {self.position_key!r} must be [..., n_agents={N}, 2], got {tuple(position.shape)}"
            )
        if velocity.shape != position.shape:
            raise ValueError(
                f"CBFShield: {self.velocity_key!r} must have the shape of {self.position_key!r} "
                f"{tuple(position.shape)}, got {tuple(velocity.shape)}"
            )
        lead = position.shape[:-2]
        B = math.prod(lead)
        cd, dev = self.compute_dtype, position.device
        x = position.reshape(B, N, 2).to(cd)
        v = velocity.reshape(B, N, 2).to(cd)
        if obstacles is None:
            obs = x.new_zeros(B, 0, 2)
        else:
            if obstacles.shape[-1] != 2:
                raise ValueError(
                    f"CBFShield: {self.obstacle_key!r} must be [..., K, 2], got {tuple(obstacles.shape)}"
                )
            if obstacles.dim() == 2:
                obstacles = obstacles.expand(*lead, *obstacles.shape)
            obs = obstacles.reshape(B, obstacles.shape[-2], 2).to(device=dev, dtype=cd)
        if self._pairs_i.device != dev:
            self.to(dev)
        return x, v, obs

    def _state(self, x: Tensor, v: Tensor, obs: Tensor, nominal: Tensor | None = None):
        """The :class:`ShieldState` of flat inputs (non-finite envs zeroed and flagged)."""
        B = x.shape[0]
        finite = torch.isfinite(x.reshape(B, -1).sum(-1) + v.reshape(B, -1).sum(-1))
        if torch.compiler.is_compiling() or not bool(finite.all()):
            x = torch.where(finite.view(B, 1, 1), x, torch.zeros_like(x))
            v = torch.where(finite.view(B, 1, 1), v, torch.zeros_like(v))
        state = ShieldState(x, v, obs, self.dynamics, nominal=nominal, pairs=self._pairs())
        state.cache["finite_state"] = finite
        state.reach = self._reach(state)
        return state

    def make_state(
        self,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None = None,
        nominal: Tensor | None = None,
    ) -> ShieldState:
        """Flatten the leading dims and build the :class:`ShieldState` (compute dtype)."""
        return self._state(*self._flatten(position, velocity, obstacles), nominal)

    def _reach(self, state: ShieldState) -> Tensor | float | None:
        """The smallest :meth:`ConstraintBuilder.reach` of the builders (``None``: unbounded)."""
        best: Tensor | float | None = None
        for builder in self.constraints:
            r = builder.reach(state)
            if r is None:
                continue
            if best is None:
                best = r
            elif isinstance(best, Tensor):
                best = torch.minimum(best, r) if isinstance(r, Tensor) else best.clamp(max=float(r))
            else:
                best = r.clamp(max=float(best)) if isinstance(r, Tensor) else min(best, float(r))
        return best

    def filter(
        self, action: Tensor, position: Tensor, velocity: Tensor, obstacles: Tensor | None = None
    ) -> ShieldOutput:
        """Shield a nominal action (no TensorDict needed).

        Args:
            action: ``[..., N, 2]`` nominal accelerations.
            position: ``[..., N, 2]``.
            velocity: ``[..., N, 2]``.
            obstacles: ``[..., K, 2]`` or ``[K, 2]`` (shared), or ``None``.

        Returns:
            :class:`ShieldOutput`.

        Examples:
            >>> out = shield.filter(u, x, v, obstacles)  # doctest: +SKIP
            >>> out.action.shape, out.fallback.shape  # doctest: +SKIP
            (torch.Size([64, 4, 2]), torch.Size([64, 1]))
        """
        t0 = time.perf_counter()
        if action.shape != position.shape:
            raise ValueError(
                f"CBFShield: {self.action_key!r} must have the shape of {self.position_key!r} "
                f"{tuple(position.shape)}, got {tuple(action.shape)}"
            )
        lead = action.shape[:-2]
        if self.unsafe_tol is not None:
            self._tol = self.unsafe_tol
        else:
            low = position.dtype != torch.float64 or velocity.dtype != torch.float64
            self._tol = 1e-4 if low else 1e-9
        x, v, obs = self._flatten(position, velocity, obstacles)
        B, N = x.shape[0], self.n_agents
        u_raw = action.reshape(B, N, 2)
        # build (pure) -> solve (backend, constraint generation) -> certify (pure)
        t1 = time.perf_counter()
        state = None
        post = None
        if self._use_planar(B * N):  # decentralized + torch: compiled, one graph does ~all
            if self.compile:
                pre = self._kernel("prepare", self._planar_fused)(x, v, obs, u_raw)
            else:
                state = self._state(x, v, obs)
                pre = self._planar_stage(state, u_raw, finish=False)
            self._report_unsafe(pre["unsafe"])
            t2 = time.perf_counter()
            u_qp, solved, info = self._solve_planar(pre)
            if "post" in pre and not info["qp_continued"] and not bool(pre["post"]["pending"]):
                post = pre["post"]  # the graph's certificate stands: nothing to redo
        elif self._joint_fused:
            pre = self._kernel("prepare", self._joint_stage)(x, v, obs, u_raw)
            self._report_unsafe(pre["unsafe"])
            t2 = time.perf_counter()
            u_qp, solved, info = self._solve_joint_fused(pre)
        else:
            if self.compile:
                pre = self._kernel("prepare", self._prepare_flat)(x, v, obs, u_raw)
            else:
                state = self._state(x, v, obs)
                pre = self._prepare(state, u_raw)
            self._report_unsafe(pre["unsafe"])
            t2 = time.perf_counter()
            solve = self._solve_joint_native if self._joint_native else self._solve
            u_qp, solved, info = solve(pre)
        t3 = time.perf_counter()
        if post is not None:
            pass
        elif self.compile and self.mode == "decentralized":
            post = self._kernel("finish", self._finish_flat)(x, v, obs, u_raw, pre, u_qp, solved)
        else:  # joint: eager certifies faster (the graph bottleneck only where needed)
            if state is None:
                state = self._state(x, v, obs)
            post = self._finish(state, u_raw, pre, u_qp, solved)
        info["time_build"] = t2 - t1
        info["time_qp"] = t3 - t2
        info["time_certify"] = time.perf_counter() - t3
        info["pass_through"] = pre["pass"]
        info["unsafe"] = pre["unsafe"] if self.mode == "joint" else pre["unsafe"].any(-1)
        info["alpha"] = post["alpha"]
        if self.mode == "decentralized":
            info["fallback_agent"] = post["fallback_agent"]
        info["time"] = time.perf_counter() - t0
        return ShieldOutput(
            action=post["action"].reshape(action.shape),
            correction=post["correction"].reshape(*lead, N, 1),
            intervened=post["intervened"].reshape(*lead, N, 1),
            fallback=post["fallback"].reshape(*lead, 1),
            info=info,
        )

    # --- torch.compile of the pure stages ---------------------------------------------------
    def _prepare_flat(self, x: Tensor, v: Tensor, obs: Tensor, u_raw: Tensor) -> dict[str, Tensor]:
        return self._prepare(self._state(x, v, obs), u_raw)

    def _finish_flat(self, x, v, obs, u_raw, pre, u_qp, solved) -> dict[str, Tensor]:
        return self._finish(self._state(x, v, obs), u_raw, pre, u_qp, solved)

    #: Working-set steps of the planar solver inside the compiled graph. On the benchmark's
    #: random-action batches (1024 envs) 3241 problems need a solve, 148 still run after
    #: 3 steps, 4 after 4, none after 5; the rest would continue outside the graph.
    _PLANAR_GRAPH_STEPS = 5

    #: Eager, ``method="auto"`` runs the planar steps from this many problems on; below,
    #: the backend's enumeration is faster (64 envs x 4 agents, one thread: 7.6 ms per
    #: step planar against 5.1 ms; 1024 envs: 15.0 against 23.9).
    _PLANAR_EAGER_MIN = 1024

    def _use_planar(self, n_problems: int) -> bool:
        if not self._planar:
            return False
        forced = self.backend.settings["method"] == "planar"
        return forced or self.compile or n_problems >= self._PLANAR_EAGER_MIN

    def _planar_fused(self, x: Tensor, v: Tensor, obs: Tensor, u_raw: Tensor) -> dict[str, Tensor]:
        """The compiled decentralized step: build, the planar steps, and the certificate."""
        return self._planar_stage(self._state(x, v, obs), u_raw, finish=True)

    def _planar_stage(self, state: ShieldState, u_raw: Tensor, finish: bool) -> dict[str, Tensor]:
        """:meth:`_prepare` plus the planar solver's start (compiled: its first steps, and
        with ``finish`` the certificate of their answer under ``"post"``).

        The QP of agent ``q`` in ``d = u - u_stop``: ``min |d - d_nom|^2`` s.t. ``g d <= s``,
        with unit rows ``g`` and ``s >= 0`` (inactive rows at ``+1e300``), so ``d = 0``
        (the stop action) is feasible and the working-set method applies as is.
        """
        pre = self._prepare(state, u_raw)
        g, s = pre["g"], pre["s"]
        y0 = (pre["q_nom"] - pre["q_stop"])[:, 0]
        tol = self._qp_tol(s)
        st = planar_init(y0)
        for k in range(self._planar_graph_steps(s)):
            st = planar_step(y0, g, s, tol, st, k == 0)
        keep = ("u_nom", "nom_ok", "unsafe", "pass", "need", "q_nom", "q_stop", "g", "s", "q_need")
        out = {k: pre[k] for k in keep}
        out.update(y0=y0, tol=tol)
        out.update(zip(_PLANAR_KEYS, st))
        out["running"], out["u_qp"], out["solved"] = self._planar_answer(out, st)
        if finish:  # without the line search (~0.4 ms here): rarely needed, redone then
            out["post"] = self._finish(
                state, u_raw, pre, out["u_qp"], out["solved"], pull_back=False
            )
        return out

    def _qp_tol(self, s: Tensor) -> Tensor:
        """``[Q]`` feasibility tolerance of the in-graph solvers on unit rows with slack
        ``s`` (inactive rows at ``+1e300``): it scales with the feasible set around the
        stop action, not with the nominal (a nominal 1e6 away must not loosen it to 1e-3)."""
        scale = s.new_ones(s.shape[0])
        if s.shape[-1]:
            scale = scale + torch.where(s < 0.5 * self._INACTIVE, s, 0.0).amax(-1)
        return self._fused_feas_tol * scale

    def _planar_graph_steps(self, s: Tensor) -> int:
        if not (self.compile and s.shape[-1]):
            return 0
        return min(self._PLANAR_GRAPH_STEPS, self._planar_cap(s))

    def _planar_cap(self, s: Tensor) -> int:
        return self.backend.settings["max_iter"] or 2 * s.shape[-1] + 4

    @staticmethod
    def _planar_answer(pre: dict[str, Tensor], st) -> tuple[Tensor, Tensor, Tensor]:
        """``(running, u_qp, solved)`` of a planar state (``u_qp``: the nominal where no
        solve was needed)."""
        q_need = pre["q_need"]
        done = st[5] | (pre["s"].shape[-1] == 0)
        ok = done & ~st[6]
        u_qp = torch.where(q_need.view(-1, 1, 1), pre["q_stop"] + st[0].unsqueeze(1), pre["q_nom"])
        return q_need & ~done & ~st[6], u_qp, ok | ~q_need

    def _solve_planar(self, pre: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Continue the planar solves still running (eager, on those problems only).

        Returns what :meth:`_solve` returns.
        """
        t0 = time.perf_counter()
        running, u_qp, solved = pre["running"], pre["u_qp"], pre["solved"]
        idx = running.nonzero().squeeze(-1)
        n_cont = int(idx.numel())
        taken = self._planar_graph_steps(pre["s"])
        cap = self._planar_cap(pre["s"])
        if n_cont and cap > taken:
            st = tuple(pre[k] for k in _PLANAR_KEYS)
            sub = tuple(t.index_select(0, idx) for t in st)
            args = tuple(pre[k].index_select(0, idx) for k in ("y0", "g", "s", "tol"))
            # eager steps: the continued batch changes size every call, and a compiled
            # kernel would recompile for small sizes (seconds each)
            sub, _ = planar_run(*args, sub, cap - taken, first=taken == 0)
            st = tuple(t.index_copy(0, idx, u) for t, u in zip(st, sub))
            _, u_qp, solved = self._planar_answer(pre, st)
        return u_qp, solved, self._fused_info(pre, solved, n_cont, t0)

    @staticmethod
    def _fused_info(pre: dict[str, Tensor], solved: Tensor, n_cont: int, t0: float) -> dict:
        """The QP stage's report of an in-graph solve (the keys :meth:`_solve` reports,
        and ``qp_continued``: the problems solved further outside the graph)."""
        n_qp = int(pre["q_need"].sum())
        return {
            "n_qp": n_qp,
            "qp_solves": n_qp,
            "qp_calls": 1,
            "qp_rows": int(pre["s"].shape[-1]),
            "qp_unsolved": int((~solved).sum()),
            "qp_continued": n_cont,
            "solve_time": time.perf_counter() - t0,
        }

    #: Active-set steps of the joint QP inside the compiled graph, for batches up to 256
    #: envs and above (scenario (a), 1024 envs, random nominals: up to 12 steps, half the
    #: problems done after 4, 97% after 8). A step costs ~0.07 ms at 64 envs, ~1.3 ms at
    #: 1024; a problem left over is re-solved eagerly (~0.5 ms per step at any size).
    _JOINT_GRAPH_STEPS = (16, 12)

    def _joint_stage(self, x: Tensor, v: Tensor, obs: Tensor, u_raw: Tensor) -> dict[str, Tensor]:
        """The compiled joint build plus the first active-set steps on every problem.

        The joint QP in ``d = u - u_stop``: ``min |d - d_nom|^2`` s.t. ``G d <= s``, with
        the compact rows made dense (unit norm over the joint input) and inactive rows at
        ``s = +1e300`` (never the most violated: they never enter the active set).
        """
        pre = self._prepare(self._state(x, v, obs), u_raw)
        g, s, ia, ib, sb = pre["g"], pre["s"], pre["ia"], pre["ib"], pre["sb"]
        Q, m = s.shape
        N = pre["q_nom"].shape[1]
        n = 2 * N
        A = self._dense(g, ia.expand(Q, m), ib.expand(Q, m), sb.expand(Q, m), N)
        y0 = (pre["q_nom"] - pre["q_stop"]).reshape(Q, n)
        tol = self._qp_tol(s)
        y, S, M, used, slot_row, u, active, p, up, code = das_init(y0, s.new_zeros(Q, m).bool())
        running = pre["q_need"]
        steps = self._JOINT_GRAPH_STEPS[0 if Q <= 256 else 1] if m else 0
        for _ in range(steps):
            y, S, M, used, slot_row, u, active, p, up, code, running = das_step(
                A, s, tol, y, S, M, used, slot_row, u, active, p, up, code, running, 1e-10
            )
        keep = ("u_nom", "nom_ok", "unsafe", "pass", "need", "q_nom", "q_stop", "q_need", "s")
        out = {k: pre[k] for k in keep}
        out.update(A=A, y0=y0, y=y, code=code, running=running)
        return out

    def _solve_joint_fused(self, pre: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Solve the joint problems the graph's steps left running (eager, from scratch,
        on those problems only), then assemble what :meth:`_solve` returns."""
        t0 = time.perf_counter()
        q_need, y, code = pre["q_need"], pre["y"], pre["code"]
        m = pre["s"].shape[-1]
        if m == 0:
            code = torch.full_like(code, int(QPStatus.SOLVED))
        idx = (q_need & (code == int(QPStatus.MAX_ITER))).nonzero().squeeze(-1)
        n_cont = int(idx.numel())
        if n_cont:
            s = pre["s"].index_select(0, idx)
            act = s < 0.5 * self._INACTIVE
            A = torch.where(act.unsqueeze(-1), pre["A"].index_select(0, idx), 0.0)
            b = torch.where(act, s, 1.0)
            # eager steps: the batch changes size every call (a compiled kernel would
            # recompile for small sizes)
            ys, _, status, _ = dual_active_set(
                pre["y0"].index_select(0, idx),
                A,
                b,
                max_iter=self.backend.settings["max_iter"],
                feas_tol=self.backend.settings["feas_tol"],
            )
            y = y.index_copy(0, idx, ys)
            code = code.index_copy(0, idx, status)
        q_nom, q_stop = pre["q_nom"], pre["q_stop"]
        u_qp = torch.where(q_need.view(-1, 1, 1), q_stop + y.view_as(q_stop), q_nom)
        solved = (code == int(QPStatus.SOLVED)) | ~q_need
        return u_qp, solved, self._fused_info(pre, solved, n_cont, t0)

    def _solve_joint_native(self, pre: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """The joint QPs that need a solve, by the native kernel on the compact rows
        (:func:`~safe_coverage.shield.backends.native.native_compact`); returns what
        :meth:`_solve` returns."""
        t0 = time.perf_counter()
        q_need, q_nom, q_stop, s = pre["q_need"], pre["q_nom"], pre["q_stop"], pre["s"]
        Q, N = q_nom.shape[:2]
        idx = q_need.nonzero().squeeze(-1)
        u_qp = q_nom.clone()
        solved = torch.ones(Q, dtype=torch.bool, device=q_nom.device)
        if idx.numel():
            si = s.index_select(0, idx)
            us = q_stop.index_select(0, idx)
            try:
                d, status, _ = native_compact(
                    (q_nom.index_select(0, idx) - us).reshape(-1, 2 * N),
                    pre["g"].index_select(0, idx),
                    si,
                    pre["ia"],
                    pre["ib"],
                    pre["sb"],
                    self._qp_tol(si),
                    max_iter=self.backend.settings["max_iter"],
                    threads=self.backend.settings["threads"],
                )
                ok = status == int(QPStatus.SOLVED)
                x = us + d.view(-1, N, 2)
            except Exception as err:  # never raise mid-rollout: the stop action, flagged
                self._warn_once(
                    "backend",
                    f"CBFShield: the native kernel raised {type(err).__name__}: {err}; using the "
                    "stop action for these steps (warned once per shield)",
                )
                x, ok = us, torch.zeros_like(idx, dtype=torch.bool)
            u_qp.index_copy_(0, idx, x)
            solved.index_copy_(0, idx, ok)
        return u_qp, solved, self._fused_info(pre, solved, 0, t0)

    def _kernel(self, name: str, fn):
        """``fn`` compiled with :func:`torch.compile` on first use (cached per shield).

        Falls back to eager, with one warning, if compilation fails. On torch 2.13 CPU the
        vectorised C++ code generation failed on such kernels (DESIGN.md): the scalar one
        (``cpp.simdlen = 1``) is used, scoped to these kernels (the process-wide inductor
        config is left alone).
        """
        if name in self._compile_failed:
            return fn
        compiled = self._compiled.get(name)
        if compiled is None:
            options = {"cpp.simdlen": 1} if self._pairs_i.device.type == "cpu" else None
            compiled = torch.compile(fn, dynamic=None, options=options)
            self._compiled[name] = compiled

        def call(*args):
            if name in self._compile_failed:
                return fn(*args)
            try:
                return compiled(*args)
            except Exception as err:  # compilation errors surface on the first call
                self._compile_failed[name] = f"{type(err).__name__}: {err}"
                self._warn_once(
                    f"compile/{name}",
                    f"CBFShield(compile=True): torch.compile of the {name!r} stage failed; running "
                    f"eager ({self._compile_failed[name][:300]})",
                )
                return fn(*args)

        return call

    def _warn_once(self, kind: str, message: str) -> None:
        if kind not in self._warned:
            self._warned.add(kind)
            warnings.warn(message, RuntimeWarning, stacklevel=3)

    def _report_unsafe(self, unsafe: Tensor) -> None:
        if bool(unsafe.any()):
            self._warn_once(
                "unsafe",
                f"CBFShield: {int(unsafe.sum())} state(s) already violate a barrier (h < 0) or are "
                "non-finite; executing the stop action there and flagging shield_fallback "
                "(warned once per shield)",
            )

    # --- stage 1: the nominal check and the QP rows (pure) ----------------------------------
    def _prepare(self, state: ShieldState, u_raw: Tensor) -> dict[str, Tensor]:
        """Nominal check, pass-through, and the QP's normalised and pruned rows.

        Returns a dict: ``u_nom``, ``nom_ok [B, N]``, ``unsafe`` / ``pass`` / ``need``
        (``[B]`` joint, ``[B, N]`` decentralized: where the certificate acts), and the QP
        data over the ``Q`` problems (``B`` joint, ``B * N`` decentralized): ``q_nom``,
        ``q_stop`` (``[Q, n, 2]``), unit rows ``g [Q, m, 2]`` with slack ``s [Q, m]``
        (``g . (d_ia + sb d_ib) <= s`` in ``d = u - u_stop``), ``keep`` (rows that can be
        active at the optimum), ``work`` (kept rows the nominal violates), ``q_need [Q]``
        (problems to solve), and the row layout ``ia, ib, sb [m]``.
        """
        B, N = state.batch_size, state.n_agents
        builders = list(self.constraints)
        local = self.mode == "decentralized"
        u_in = u_raw.to(self.compute_dtype)
        nom_ok = torch.isfinite(u_in[..., 0]) & torch.isfinite(u_in[..., 1])  # [B, N]
        u_stop = state.u_stop
        u_nom = torch.where(nom_ok.unsqueeze(-1), u_in, u_stop)
        state.nominal = u_nom
        d_nom = u_nom - u_stop
        a, b, c = cert.stack_quadratics(builders, state, d_nom, local=local)
        finite = state.cache["finite_state"]
        if local:
            finite = finite.unsqueeze(-1)
        if c.shape[-1]:
            unsafe = (c.amin(-1) < -self._tol) | ~finite
            ok = (a + b + c.clamp_min(0.0)).amin(-1) >= 0
        else:
            unsafe, ok = ~finite, torch.ones_like(finite)
        if local:
            pass_ = ok & ~unsafe & nom_ok
        else:
            ones = torch.ones(B, dtype=state.dtype, device=state.device)
            ok = ok & cert.requirement_holds(builders, state, d_nom, ones)
            pass_ = ok & ~unsafe & nom_ok.all(-1)
        need = ~pass_ & ~unsafe
        # the QP rows: unit-norm (in the joint input), tightened, inactive ones at +big
        g, slack, mask, ia, ib, sb = (
            self._local_rows_compact(state) if local else self._joint_rows(state)
        )
        s = self._tighten(slack, mask)
        n = 1 if local else N
        q_nom, q_stop = u_nom.reshape(-1, n, 2), u_stop.reshape(-1, n, 2)
        d = q_nom - q_stop
        gd = self._row_values(g, ia, ib, sb, d)  # [Q, m]
        if gd.shape[-1]:
            # ratio test: u_stop + a d is feasible for a <= s / gd (rows with gd > 0);
            # ratio < 1 exactly where the nominal violates a row
            ratio = (s + 1e-200) / gd.clamp_min(1e-300)
            viol = ratio < 1.0
            a_min = ratio.amin(-1)
            q_need = need.reshape(-1) & (a_min < 1.0)
            a_hat = a_min.clamp(0.0, 1.0)
        else:
            viol = torch.zeros_like(gd, dtype=torch.bool)
            a_hat = torch.ones_like(d[:, 0, 0])
            q_need = torch.zeros_like(need.reshape(-1))
        # the optimum lies in the ball around the nominal through the feasible point
        # u_stop + a_hat d: a row that holds on the whole ball is redundant (the rows the
        # nominal violates are kept: viol is a subset of keep)
        radius = (1.0 - a_hat) * sqnorm(d).sum(-1).sqrt()
        keep = gd + radius.unsqueeze(-1) > s
        return {
            "u_nom": u_nom,
            "nom_ok": nom_ok,
            "unsafe": unsafe,
            "pass": pass_,
            "need": need,
            "q_nom": q_nom,
            "q_stop": q_stop,
            "g": g,
            "s": s,
            "keep": keep,
            "work": viol,
            "q_need": q_need,
            "ia": ia,
            "ib": ib,
            "sb": sb,
        }

    def _layout(self, state: ShieldState, parts: list[tuple[str, int, int]]):
        """Row layout ``(ia, ib, sb)`` of the joint rows, built once per shape.

        ``parts``: per builder ``(coupling, n_entities, rows_per_entity)``.
        """
        key = (tuple(parts), str(state.device), state.dtype)
        # compiled: constants of the graph (no cache, whose mutation would force a recompile)
        lay = None if torch.compiler.is_compiling() else self._layouts.get(key)
        if lay is None:
            dev, dt = state.device, state.dtype
            ia, ib, sb = [], [], []
            for coupling, count, r in parts:
                if coupling == "pair":
                    ia.append(state.pairs.i.repeat_interleave(r))
                    ib.append(state.pairs.j.repeat_interleave(r))
                    sb.append(torch.full((count * r,), -1.0, dtype=dt, device=dev))
                else:
                    agent = torch.arange(count, device=dev).repeat_interleave(r)
                    ia.append(agent)
                    ib.append(agent)
                    sb.append(torch.zeros(count * r, dtype=dt, device=dev))
            if parts:
                lay = (torch.cat(ia), torch.cat(ib), torch.cat(sb))
            else:
                e = torch.zeros(0, dtype=torch.long, device=dev)
                lay = (e, e, torch.zeros(0, dtype=dt, device=dev))
            if not torch.compiler.is_compiling():
                self._layouts[key] = lay
        return lay

    @staticmethod
    def _cat(parts: list[Tensor], dim: int) -> Tensor:
        return torch.cat(parts, dim) if len(parts) > 1 else parts[0]

    def _joint_rows(self, state: ShieldState):
        """Every builder's unit rows over the joint input in compact form.

        Returns ``(g [B, m, 2], slack [B, m], mask [B, m], ia [m], ib [m], sb [m])``: row
        ``r`` reads ``g_r . (d_ia + sb_r d_ib) <= slack_r`` with ``d = u - u_stop`` (a pair
        row has ``sb = -1``, an agent row ``sb = 0``), unit norm over the joint input.
        """
        B = state.batch_size
        gs, hs, ms, parts = [], [], [], []
        for builder in self.constraints:
            rows = builder.joint_rows(state)
            parts.append((rows.coupling, rows.g.shape[1], rows.g.shape[2]))
            gs.append(rows.g.reshape(B, -1, 2))
            hs.append(rows.h.reshape(B, -1))
            ms.append(rows.mask.reshape(B, -1))
        ia, ib, sb = self._layout(state, parts)
        if not gs:
            z = state.xi.new_zeros(B, 0)
            return state.xi.new_zeros(B, 0, 2), z, z.bool(), ia, ib, sb
        return self._cat(gs, 1), self._cat(hs, 1), self._cat(ms, 1), ia, ib, sb

    def _local_rows(self, state: ShieldState) -> tuple[Tensor, Tensor, Tensor]:
        """Per-agent unit rows ``g [B, N, m, 2]`` in stop-action form ``g . (u_i - u_stop_i) <= h``."""
        B, N = state.batch_size, state.n_agents
        parts = []
        for builder in self.constraints:
            rows = builder.local_rows(state)
            if isinstance(rows, Rows):
                g, h, mask, norm = rows.g, rows.h, rows.mask, rows.norm
            else:  # a user override returning (g, h, mask)
                (g, h, mask), norm = rows, None
            g, h = unit_rows(g, h, norm)
            parts.append((g, h, mask))
        if not parts:
            z = state.xi.new_zeros(B, N, 0)
            return state.xi.new_zeros(B, N, 0, 2), z, z.bool()
        return (
            self._cat([p[0] for p in parts], 2),
            self._cat([p[1] for p in parts], 2),
            self._cat([p[2] for p in parts], 2),
        )

    def _local_rows_compact(self, state: ShieldState):
        g, slack, mask = self._local_rows(state)
        B, N, m = slack.shape
        zero = torch.zeros(m, dtype=torch.long, device=state.device)
        return (
            g.reshape(B * N, m, 2),
            slack.reshape(B * N, m),
            mask.reshape(B * N, m),
            zero,
            zero,
            state.xi.new_zeros(m),
        )

    # --- stage 3: certify and assemble the outputs (pure) ----------------------------------
    def _finish(
        self,
        state: ShieldState,
        u_raw: Tensor,
        pre: dict[str, Tensor],
        u_qp: Tensor,
        solved: Tensor,
        pull_back: bool = True,
    ) -> dict[str, Tensor]:
        """Certify the QP answers and build the outputs (see :class:`ShieldOutput`).

        ``pull_back=False`` (decentralized only): no line search; ``"pending"`` says
        whether an agent that needed it failed its check (then certify again)."""
        B, N = state.batch_size, state.n_agents
        builders = list(self.constraints)
        u_nom, unsafe, need, nom_ok = pre["u_nom"], pre["unsafe"], pre["need"], pre["nom_ok"]
        cand = u_qp.reshape(B, N, 2)
        out: dict[str, Tensor] = {}
        if self.mode == "joint":
            res = cert.certify_joint(builders, state, cand, solved)
            safe = torch.where(need.view(B, 1, 1), res.action, u_nom)
            alpha = torch.where(need, res.alpha, torch.ones_like(res.alpha))
            fallback = unsafe | (need & ~res.exact_ok)
            safe = torch.where(unsafe.view(B, 1, 1), state.u_stop, safe)
            pass_agent = pre["pass"].unsqueeze(-1).expand(B, N)
        else:
            res = cert.certify_local(
                builders, state, cand, solved.reshape(B, N), pull_back=pull_back
            )
            if not pull_back:
                out["pending"] = (need & (res.alpha < 1)).any()
            safe = torch.where(need.unsqueeze(-1), res.action, u_nom)
            alpha = torch.where(need, res.alpha, torch.ones_like(res.alpha))
            fallback_agent = unsafe | (need & ~res.exact_ok)
            safe = torch.where(unsafe.unsqueeze(-1), state.u_stop, safe)
            pass_agent = pre["pass"]
            out["fallback_agent"] = fallback_agent
            fallback = fallback_agent.any(-1)
        action = torch.where(pass_agent.unsqueeze(-1), u_raw, safe.to(u_raw.dtype))
        u_in = u_raw.to(self.compute_dtype)
        ref = torch.where(nom_ok.unsqueeze(-1), u_in, torch.zeros_like(u_in))
        corr = sqnorm(action.to(self.compute_dtype) - ref).sqrt().unsqueeze(-1)
        intervened = (corr > self.intervention_tol) | ~nom_ok.unsqueeze(-1)
        out.update(
            action=action,
            correction=corr.to(u_raw.dtype),
            intervened=intervened,
            fallback=fallback | ~nom_ok.all(-1),
            alpha=alpha,
        )
        return out

    # --- stage 2: the QP (backend calls, constraint generation) ------------------------------
    #: Slack of an inactive row: never violated, never kept (the computing dtype is float64).
    _INACTIVE = 1e300

    def _tighten(self, slack: Tensor, mask: Tensor) -> Tensor:
        """Slack of unit rows clamped at 0 (rounding-level negative slack: the stop action
        stays feasible), tightened by ``qp_tightening`` (at most half), inactive rows at
        ``+1e300``."""
        s = slack.clamp_min(0.0)
        s = s - (0.5 * s).clamp_max(self.qp_tightening)
        return torch.where(mask, s, self._INACTIVE)

    @staticmethod
    def _row_values(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, z: Tensor) -> Tensor:
        """Row values ``g_r . (z_ia + sb_r z_ib)`` for ``z [Q, N, 2]``, ``[Q, m]``."""
        if z.shape[1] == 1:  # per-agent problems: every row acts on the one agent
            return dot(g, z)
        zz = z.index_select(1, ia) + sb.unsqueeze(-1) * z.index_select(1, ib)
        return dot(g, zz)

    @staticmethod
    def _dense(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, n_agents: int) -> Tensor:
        """Dense ``G [Q, m, 2N]`` from compact rows (``ia/ib/sb`` are ``[Q, m]`` here)."""
        Q, m = g.shape[:2]
        if n_agents == 1:
            return g
        G = g.new_zeros(Q, m, n_agents, 2)
        G.scatter_(2, ia.view(Q, m, 1, 1).expand(Q, m, 1, 2), g.unsqueeze(2))
        G.scatter_add_(
            2, ib.view(Q, m, 1, 1).expand(Q, m, 1, 2), (sb.unsqueeze(-1) * g).unsqueeze(2)
        )
        return G.reshape(Q, m, 2 * n_agents)

    def build_qp(
        self, action: Tensor, position: Tensor, velocity: Tensor, obstacles: Tensor | None = None
    ) -> QPProblem:
        """The full projection QP the shield solves (before its exact row pruning).

        Joint mode: ``B`` problems over ``2N`` inputs; decentralized: ``B * N`` problems
        over 2 inputs (agent-major within an env). Non-finite nominals are replaced by
        the stop action, as in :meth:`filter`. Rows are unit-norm and tightened.
        """
        state = self.make_state(position, velocity, obstacles)
        B, N = state.batch_size, state.n_agents
        u = action.reshape(B, N, 2).to(self.compute_dtype)
        u = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, state.u_stop)
        state.nominal = u
        if self.mode == "joint":
            g, slack, valid, ia, ib, sb = self._joint_rows(state)
            u_nom, u_stop, n = u, state.u_stop, N
        else:
            g, slack, valid, ia, ib, sb = self._local_rows_compact(state)
            u_nom, u_stop, n = u.reshape(B * N, 1, 2), state.u_stop.reshape(B * N, 1, 2), 1
        s = self._tighten(slack, valid)
        h = s + self._row_values(g, ia, ib, sb, u_stop)
        Q, m = s.shape
        G = self._dense(g, ia.expand(Q, m), ib.expand(Q, m), sb.expand(Q, m), n)
        return QPProblem.projection(
            u_nom.reshape(Q, 2 * n), G, torch.where(valid, h, torch.ones_like(h)), valid
        )

    def _solve(self, pre: dict[str, Tensor]) -> tuple[Tensor, Tensor, dict[str, Any]]:
        """Solve ``min ||u - u_nom||^2`` s.t. the kept rows where ``q_need``.

        Constraint generation (exact for the QP): solve with the rows the nominal
        violates, add every kept row the answer violates, re-solve those problems; after
        ``generation_rounds`` the rest get every kept row. A sub-problem's optimum that
        satisfies all rows is the full problem's optimum (its feasible set is larger).
        Returns ``(u_qp [Q, n, 2], solved [Q], info)``; ``u_qp`` is the nominal where no
        solve was needed.
        """
        u_nom = pre["q_nom"]
        ia, ib, sb = pre["ia"], pre["ib"], pre["sb"]
        Q = u_nom.shape[0]
        u_qp = u_nom.clone()
        solved = torch.ones(Q, dtype=torch.bool, device=u_nom.device)
        info: dict[str, Any] = {"n_qp": 0, "solve_time": 0.0}
        idx = pre["q_need"].nonzero().squeeze(-1)
        n_qp = int(idx.numel())
        if n_qp == 0:
            return u_qp, solved, info
        g, s, keep, work, un, us = (
            pre[k].index_select(0, idx) for k in ("g", "s", "keep", "work", "q_nom", "q_stop")
        )
        n_calls, n_solved, t_solve, m_seen, n_bad = 0, 0, 0.0, 0, 0
        for round_ in range(self.generation_rounds + 1):
            last = round_ == self.generation_rounds
            x, status, dt_solve, m_used = self._solve_subset(
                un, us, g, s, ia, ib, sb, keep if last else work
            )
            n_calls += 1
            n_solved += int(idx.numel())
            t_solve += dt_solve
            m_seen = max(m_seen, m_used)
            good = torch.isfinite(x.reshape(x.shape[0], -1).sum(-1))
            x = torch.where(good.view(-1, 1, 1), x, us)
            ok = (status == int(QPStatus.SOLVED)) & good
            u_qp.index_copy_(0, idx, x)
            solved.index_copy_(0, idx, ok)
            if last:
                break
            # rows the answer violates (against the untightened slack: tolerance-level
            # misses are left to the certificate)
            vals = self._row_values(g, ia, ib, sb, x - us)
            missed = keep & ~work & (vals > s + self.qp_tightening)
            sel = (ok & missed.any(-1)).nonzero().squeeze(-1)
            if sel.numel() == 0:
                break
            work = work | missed
            idx, g, s, keep, work, un, us = (
                t.index_select(0, sel) for t in (idx, g, s, keep, work, un, us)
            )
        n_bad = int((~solved).sum())
        info.update(
            n_qp=n_qp,
            qp_solves=n_solved,
            qp_calls=n_calls,
            solve_time=t_solve,
            qp_rows=m_seen,
            qp_unsolved=n_bad,
        )
        return u_qp, solved, info

    def _solve_subset(self, u_nom, u_stop, g, s, ia, ib, sb, rows):
        """Solve the problems ``u_nom [q, n, 2]`` with the row mask ``rows [q, m]`` (compacted)."""
        q, n_agents = u_nom.shape[:2]
        m = rows.shape[1]
        m_max = max(int(rows.sum(-1).max()), 1) if m else 1
        if m == 0:
            gs, ss, ks = g.new_zeros(q, 1, 2), s.new_ones(q, 1), rows.new_zeros(q, 1)
            ia_s = ib_s = ia.new_zeros(q, 1)
            sb_s = sb.new_zeros(q, 1)
        else:
            # the active rows first (their order within a problem is irrelevant)
            order = true_first(rows)[:, :m_max]
            ks = rows.gather(1, order)
            gs = g.gather(1, order.unsqueeze(-1).expand(-1, -1, 2))
            ss = s.gather(1, order)
            if n_agents == 1:  # per-agent problems: the layout is trivial
                ia_s = ib_s = sb_s = order
            else:
                ia_s, ib_s, sb_s = ia[order], ib[order], sb[order]
        h = ss + self._row_values_compact(gs, ia_s, ib_s, sb_s, u_stop)
        h = torch.where(ks, h, torch.ones_like(h))
        G = self._dense(gs, ia_s, ib_s, sb_s, n_agents)
        problem = QPProblem.projection(u_nom.reshape(q, 2 * n_agents), G, h, ks)
        t0 = time.perf_counter()
        try:
            sol = self.backend.solve(problem)
            x = sol.x.to(dtype=u_nom.dtype, device=u_nom.device).reshape(q, n_agents, 2)
            status = sol.status.to(u_nom.device).reshape(-1)
        except Exception as err:  # never raise mid-rollout: fall back to the stop action
            self._warn_once(
                "backend",
                f"CBFShield: QP backend {self.backend_name!r} raised {type(err).__name__}: {err}; "
                "using the stop action for these steps (warned once per shield)",
            )
            x = u_stop.clone()
            status = torch.full((q,), int(QPStatus.ERROR), dtype=torch.long, device=u_nom.device)
        return x, status, time.perf_counter() - t0, m_max

    @staticmethod
    def _row_values_compact(g: Tensor, ia: Tensor, ib: Tensor, sb: Tensor, z: Tensor) -> Tensor:
        """:meth:`_row_values` with per-problem layouts ``ia, ib, sb [q, m]``."""
        if z.shape[1] == 1:
            return dot(g, z)
        zi = z.gather(1, ia.unsqueeze(-1).expand(-1, -1, 2))
        zj = z.gather(1, ib.unsqueeze(-1).expand(-1, -1, 2))
        return dot(g, zi + sb.unsqueeze(-1) * zj)

    # --- diagnostics ----------------------------------------------------------------------------------
    def violations(
        self, action: Tensor, position: Tensor, velocity: Tensor, obstacles: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """Exact joint check of an executed action: ``(max violation [B], graph broken [B])``.

        Evaluates every builder's exact condition jointly (whatever the mode) and the
        joint requirement (connected predicted graph); for measuring decentralized mode.
        """
        state = self.make_state(position, velocity, obstacles)
        u = action.reshape(state.batch_size, self.n_agents, 2).to(self.compute_dtype)
        state.nominal = u
        return cert.joint_violation(list(self.constraints), state, u)

    # ------------------------------------------------------------------------------------
    # TorchRL plumbing
    # ------------------------------------------------------------------------------------
    def _get(self, tensordict: TensorDictBase, key: NestedKey, what: str) -> Tensor:
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"CBFShield: the {what} key {key!r} is missing from the tensordict; available keys: "
                f"{[unravel_key(k) for k in tensordict.keys(True, True)]}"
            )
        return value

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = self._get(tensordict, self.action_key, "action")
        position = self._get(tensordict, self.position_key, "position")
        velocity = self._get(tensordict, self.velocity_key, "velocity")
        obstacles = (
            self._get(tensordict, self.obstacle_key, "obstacle") if self._needs_obstacles else None
        )
        out = self.filter(action, position, velocity, obstacles)
        tensordict.set(self.action_key, out.action)
        tensordict.set(self.safe_action_key, out.action)
        tensordict.set(self.correction_key, out.correction)
        tensordict.set(self.intervened_key, out.intervened)
        tensordict.set(self.fallback_key, out.fallback)
        self._last_info = out.info
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # ``tensordict`` is the (shallow-cloned) input the inverse pass wrote into; move the
        # shield's outputs to "next", where they line up with this step's action.
        for key in (
            self.safe_action_key,
            self.correction_key,
            self.intervened_key,
            self.fallback_key,
        ):
            next_tensordict.set(
                key, self._get(tensordict, key, "shield output (run the inverse pass first)")
            )
        if self.intervention_penalty > 0:
            reward = self._get(next_tensordict, self.reward_key, "reward")
            corr = tensordict.get(self.correction_key)
            if reward.shape != corr.shape:
                corr = corr.sum(-2)
            if reward.shape != corr.shape:
                raise ValueError(
                    f"CBFShield: reward {self.reward_key!r} of shape {tuple(reward.shape)} matches neither the "
                    f"per-agent correction {tuple(tensordict.get(self.correction_key).shape)} nor a shared [..., 1]"
                )
            next_tensordict.set(
                self.reward_key, reward - self.intervention_penalty * corr.to(reward.dtype)
            )
        return next_tensordict

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        position = self._get(tensordict_reset, self.position_key, "position")
        dtype = self._action_dtype or position.dtype
        agents = position.shape[:-1]
        dev = position.device
        tensordict_reset.set(self.safe_action_key, torch.zeros(*agents, 2, dtype=dtype, device=dev))
        tensordict_reset.set(self.correction_key, torch.zeros(*agents, 1, dtype=dtype, device=dev))
        tensordict_reset.set(
            self.intervened_key, torch.zeros(*agents, 1, dtype=torch.bool, device=dev)
        )
        tensordict_reset.set(
            self.fallback_key,
            torch.zeros(*tensordict_reset.batch_size, 1, dtype=torch.bool, device=dev),
        )
        return tensordict_reset

    def transform_action_spec(self, action_spec):
        # Walk the nested spec explicitly (decorator helpers skip nested action keys).
        if isinstance(action_spec, Composite):
            keys = _key_list(action_spec)
            if self.action_key not in keys:
                # ValueError, not KeyError: TorchRL's spec properties swallow KeyErrors.
                raise ValueError(
                    f"CBFShield: action_key {self.action_key!r} is not in the action spec; available: {keys}"
                )
            leaf = action_spec[self.action_key]
        else:
            leaf = action_spec
        if tuple(leaf.shape[-2:]) != (self.n_agents, 2):
            raise ValueError(
                f"CBFShield: action {self.action_key!r} must be [..., n_agents={self.n_agents}, 2], "
                f"got spec shape {tuple(leaf.shape)}"
            )
        if not leaf.dtype.is_floating_point:
            raise ValueError(
                f"CBFShield: action {self.action_key!r} must be continuous, got dtype {leaf.dtype}"
            )
        self._action_dtype = leaf.dtype
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = _key_list(observation_spec)
        for key, what in ((self.position_key, "position_key"), (self.velocity_key, "velocity_key")):
            if key not in keys:
                raise KeyError(
                    f"CBFShield: {what} {key!r} is not in the observation spec; available: {keys}"
                )
        if self._needs_obstacles and self.obstacle_key not in keys:
            raise KeyError(
                f"CBFShield: obstacle_key {self.obstacle_key!r} is not in the observation spec (pass "
                f"obstacle_key=None for an env without obstacles); available: {keys}"
            )
        pos = observation_spec[self.position_key]
        if tuple(pos.shape[-2:]) != (self.n_agents, 2):
            raise ValueError(
                f"CBFShield: {self.position_key!r} must be [..., n_agents={self.n_agents}, 2], got {tuple(pos.shape)}"
            )
        dtype = self._action_dtype
        if dtype is None:
            parent = self.parent
            try:
                dtype = (
                    parent.full_action_spec[self.action_key].dtype if parent is not None else None
                )
            except KeyError:
                dtype = None
            dtype = dtype or pos.dtype
            self._action_dtype = dtype
        dev = pos.device
        agents = tuple(pos.shape[:-1])
        observation_spec[self.safe_action_key] = Unbounded(
            shape=(*agents, 2), dtype=dtype, device=dev
        )
        observation_spec[self.correction_key] = Unbounded(
            shape=(*agents, 1), dtype=dtype, device=dev
        )
        observation_spec[self.intervened_key] = Categorical(
            2, shape=(*agents, 1), dtype=torch.bool, device=dev
        )
        observation_spec[self.fallback_key] = Categorical(
            2, shape=(*observation_spec.shape, 1), dtype=torch.bool, device=dev
        )
        return observation_spec

    def transform_reward_spec(self, reward_spec):
        if self.intervention_penalty > 0 and isinstance(reward_spec, Composite):
            keys = _key_list(reward_spec)
            if self.reward_key not in keys:
                raise KeyError(
                    f"CBFShield: intervention_penalty > 0 but reward_key {self.reward_key!r} is not in the "
                    f"reward spec; available: {keys}"
                )
        return reward_spec

    def __repr__(self) -> str:
        names = ", ".join(c.name for c in self.constraints)
        return (
            f"{type(self).__name__}(mode={self.mode!r}, backend={self.backend_name!r}, n_agents={self.n_agents}, "
            f"constraints=[{names}], action_key={self.action_key!r})"
        )
