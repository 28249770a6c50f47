r"""The CBF shield as a TorchRL transform (paper Section IV-C, eq. 17-23).

Per step, for every environment of the batch, three stages, each its own module:

1. **Build** (`safe_coverage.shield.build`, pure): the nominal check -- a nominal that
   already satisfies every exact condition (and, in joint mode, keeps the predicted
   communication graph connected) is executed unchanged, bit-exact, and needs no QP --
   and the QP's rows, linearised at the stop action
   (`safe_coverage.shield.constraints`).
2. **Solve** (`safe_coverage.shield.solve`): the projection QP

   $$
   u^\star = \arg\min_u \|u - \tilde u\|^2 \quad \text{s.t.} \quad G u \le h ,
   $$

   by the strategy the backend supplies (`QPBackend.solve_strategy`), else by
   constraint generation over the backend's `solve`. `mode="joint"`: one QP per
   environment over all `2N` inputs; `mode="decentralized"`: one 2-variable QP per
   agent, pairwise rows split by shared responsibility.
3. **Certify** (`safe_coverage.shield.certify`, pure): check the exact conditions and
   pull back towards the stop action where needed (`safe_coverage.shield.certificate`).

Where the outputs land (the TorchRL rollout of a `TransformedEnv(env, CBFShield(...))`):

- `("agents", "action")` -- the policy's nominal action, untouched (root).
- `("next", "agents", "action_safe")` -- the action the env executed at this step.
- `("next", "agents", "shield_correction")` -- `||u_safe - u_nominal||` per agent.
- `("next", "agents", "shield_intervened")` -- bool per agent.
- `("next", "shield_fallback")` -- bool per env: the certificate pulled the QP's
  answer back (or the QP was unsolved, the nominal non-finite, the state unsafe).

They are observation keys: like every `"next"` entry, `step_mdp` copies them to the
root of the following step, so the *root* entries of step `t` describe step `t-1`
(zeros/False after a reset), while `("next", ...)` of step `t` is aligned with step
`t`'s `("agents", "action")`.
"""

from __future__ import annotations

import copy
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
from safe_coverage.shield._checks import check_int, check_positive
from safe_coverage.shield._compile import CompileCache
from safe_coverage.shield.build import BuildStage, Screen, unsafe_tolerance
from safe_coverage.shield.certify import CertifyStage, Outcome, delivered_dtype
from safe_coverage.shield.constraints import ConstraintBuilder, PairIndex, ShieldState
from safe_coverage.shield.disturbance import Disturbance
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.presets import shield_from_spec
from safe_coverage.shield.qp import QPProblem
from safe_coverage.shield.solve import ConstraintGeneration, SolveStrategy

__all__ = ["CBFShield", "ShieldOutput", "MODES"]

MODES = ("joint", "decentralized")


@dataclass
class ShieldOutput:
    """What `CBFShield.filter` returns (leading dims as the input's).

    Attributes:
        action: `[..., N, 2]` the executed (safe) action, in the nominal's dtype (at
            least float32: `certify.delivered_dtype`).
        correction: `[..., N, 1]` `||action - nominal||` (non-finite nominal
            entries count as 0).
        intervened: `[..., N, 1]` bool, `correction > intervention_tol` or a
            non-finite nominal.
        fallback: `[..., 1]` bool, the certificate had to act (see the module docstring).
        info: diagnostics, flattened over the leading dims: `pass_through` (bool
            `[B]` joint / `[B, N]` decentralized), `unsafe` `[B]`, `alpha` (the
            certificate's step, same shape as `pass_through`), `n_qp` (problems
            needing a solve), `qp_solves` / `qp_calls` / `qp_rows` (constraint
            generation), `qp_unsolved`, `qp_timed_out` (left unsolved by the time
            budget), `solve_time` (inside the backend), `time`,
            and the stages `time_build` (nominal check and rows), `time_qp` (the QP
            stage, backend included) and `time_certify` [s]; a strategy that starts
            inside the compiled build graph also `qp_continued` (problems solved
            further outside it); decentralized also `fallback_agent` `[B, N]`.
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


class CBFShield(Transform):
    r"""Discrete-time CBF safety filter on a (multi-agent) double-integrator action.

    Works in a `TransformedEnv` (also around or inside `SerialEnv` / `ParallelEnv`),
    with collectors, for any batch size, on CPU and CUDA; tensors it owns are buffers.
    The shield reads the state from TensorDict keys and knows nothing about the task.
    Like TorchRL's action transforms it is `invertible` and does its work in the
    inverse pass (`_inv_call`): for every active barrier $h$ the executed action keeps

    $$
    h(\xi_{k+1}) \ge (1 - \eta)\, h(\xi_k), \qquad
    \xi_{k+1} = \xi_k + \Delta t\, v_k + \Delta t^2 u_k .
    $$

    Args:
        constraints: the `ConstraintBuilder`s.

    Keyword Args:
        dynamics: the `DoubleIntegrator` (required).
        n_agents: `N` (required; index tensors of the pairs are built once).
        mode: `"joint"` (one QP per env over all `2N` inputs) or `"decentralized"`
            (one 2-variable QP per agent, shared responsibility).
        backend: a registry name (`"torch"`, `"daqp"`, ... see
            `safe_coverage.shield.backends.get_backend`) or an object with
            `.solve(QPProblem) -> QPSolution`.
        backend_settings: settings passed to the registry for a named backend.
        action_key: the nominal action `[..., N, 2]`; also where the executed action
            is written for the wrapped env. Default `("agents", "action")`.
        position_key / velocity_key: `[..., N, 2]` state keys.
        obstacle_key: `[..., K, 2]` obstacle centres (`K` may be 0; non-finite rows
            are absent). `None`: no obstacles. Only read if a builder `reads_obstacles`.
        safe_action_key / correction_key / intervened_key: outputs, default siblings of
            `action_key` named `action_safe`, `shield_correction`, `shield_intervened`.
        fallback_key: the per-env output, default `"shield_fallback"`.
        reward_key: where the intervention penalty is added (`[..., N, 1]` per agent,
            or `[..., 1]` for a shared reward).
        intervention_penalty: `>= 0`; the reward gets `- penalty * correction`. Off by
            default.
        qp_tightening: rows are tightened by this much (in units of `u`, at most half
            their slack) so a backend's tolerance does not trip the certificate.
        unsafe_tol: a condition below `-unsafe_tol` at the stop action (a barrier
            `h(xi_k) < 0`) marks the state unsafe: flagged, stop action, one warning.
            Within the tolerance (rounding of the env's state) the condition is certified
            as "does not decrease". `None`: `1e-9` for a float64 state, `1e-4` for
            lower precision (barrier units, m^2).
        intervention_tol: `shield_intervened` is `correction > intervention_tol`.
        generation_rounds: rounds of constraint generation before the QP is solved with
            every (non-redundant) row: first only the rows the nominal violates, then
            those the answer violates. Exact; `0` solves with every row at once. (A
            backend's own strategy may not need it: the torch backend's decentralized
            planar method only ever looks at the most violated row.)
        dtype: the internal computing dtype; only `torch.float64` is accepted (see
            `docs/shield.md`: in float32 many random-action steps fall back). Inputs of
            any float dtype are converted; the action keeps its dtype, float16 and
            bfloat16 nominals get a float32 action (`certify.delivered_dtype`).
        compile: run the pure build stage (and, in decentralized mode, the certify
            stage) through `torch.compile`, lazily on the first call and cached per
            shield, and the backend's own kernels too (its `compile_setting`, unless
            `backend_settings` sets it). A backend's solve strategy may start inside
            the build graph: the torch backend's decentralized planar steps (and the
            certificate after them) and its joint active-set steps; the few problems
            still running continue outside the graph. The joint certificate stays
            eager (its graph-bottleneck search runs only where the predicted graph
            disconnects, which a branch-free compiled graph cannot skip). If
            compilation fails the shield warns once and runs eager. Compiling takes
            tens of seconds on a CPU (once per batch-size regime); outputs equal the
            eager ones up to floating-point reassociation.
        disturbance: a `Disturbance` (bounded position / velocity error per agent and
            step, optionally a one-step actuation delay): every builder's condition is
            tightened by the worst case of the error (robust margins, docs/shield.md
            "Robust margins"), so the executed action keeps every barrier for every
            disturbance within the bound wherever `shield_fallback` is not set. `None`
            (default): the exact model. Builders without a robust form
            (`ConstraintBuilder.disturbed` is `None`) are refused.
        pending_key: with `Disturbance(delay=True)`, where the env reports the action it
            applies at its next step (`[..., N, 2]`, the previous step's certified
            action); the shield certifies its action for the state that one produces.
        time_limit_s: the wall-clock budget [s] of one call's QP stage (`None`: none).
            Every backend call gets what is left of it (`QPBackend.solve`'s
            `time_limit_s`: a backend's loop over problems stops there, a native solver
            with a time limit gets the rest); the problems left unsolved take the stop
            action, certified and flagged (`shield_fallback`), with one warning. A call
            can overrun it by one problem's iteration-capped work (one chunk for
            `proxqp-batch`). The torch and native backends' own strategies run fixed
            step caps instead (milliseconds). Default `None`: every backend's work is
            bounded by its iteration caps alone (`QPBackend.iteration_caps`) and the
            results do not depend on the machine's speed; a budget makes them depend on
            it in every step that reaches it.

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
        disturbance: Disturbance | None = None,
        pending_key: NestedKey = ("agents", "action_pending"),
        time_limit_s: float | None = None,
    ) -> None:
        if mode not in MODES:
            raise ValueError(f"CBFShield(mode={mode!r}); accepted values: {list(MODES)}")
        if not isinstance(dynamics, DoubleIntegrator):
            raise TypeError(
                f"CBFShield(dynamics=...) must be a DoubleIntegrator, got {type(dynamics).__name__}"
            )
        check_int("CBFShield", "n_agents", n_agents, minimum=1)
        constraints = list(constraints)
        if disturbance is not None and not isinstance(disturbance, Disturbance):
            raise TypeError(
                f"CBFShield(disturbance=...) must be a Disturbance or None, got {type(disturbance).__name__}"
            )
        if disturbance is not None and disturbance.active:
            constraints = self._robust_builders(constraints, disturbance, dynamics)
        else:
            disturbance = None
        for k, c in enumerate(constraints):
            if not isinstance(c, ConstraintBuilder):
                raise TypeError(
                    f"CBFShield(constraints[{k}]) must be a ConstraintBuilder, got {type(c).__name__}"
                )
            if mode == "decentralized" and not c.supports_decentralized():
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
            check_positive("CBFShield", name, value, allow_zero=True)
        if time_limit_s is not None:
            try:
                time_limit_s = check_positive("CBFShield", "time_limit_s", time_limit_s)
            except ValueError as err:
                raise ValueError(f"{err} of seconds, or None (no wall-clock budget)") from None
        if dtype != torch.float64:
            raise ValueError(
                f"CBFShield(dtype={dtype!r}): the computing dtype must be torch.float64 (float32 "
                "states and actions are accepted and converted; computing in float32 left "
                "tolerance-level misses that sent many random-action steps to the fallback)"
            )
        action_key = unravel_key(action_key)
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key]
        )
        # --- keys ---------------------------------------------------------------------------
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
        self._needs_obstacles = self.obstacle_key is not None and any(
            c.reads_obstacles for c in constraints
        )
        # --- options ------------------------------------------------------------------------
        self.constraints = torch.nn.ModuleList(constraints)
        self.dynamics = dynamics
        self.n_agents = n_agents
        self.mode = mode
        self.intervention_penalty = float(intervention_penalty)
        self.qp_tightening = float(qp_tightening)
        self.unsafe_tol = None if unsafe_tol is None else float(unsafe_tol)
        self.intervention_tol = float(intervention_tol)
        self.generation_rounds = check_int(
            "CBFShield", "generation_rounds", generation_rounds, minimum=0
        )
        self.time_limit_s = time_limit_s
        self.compute_dtype = dtype
        self.compile = bool(compile)
        self.disturbance = disturbance
        self.delay = disturbance is not None and disturbance.delay
        self.pending_key = unravel_key(pending_key)
        robust = any(c.error > 0 for c in constraints)
        # --- the stages ---------------------------------------------------------------------
        local = mode == "decentralized"
        self.backend_name, self.backend = self._resolve_backend(
            backend, backend_settings, self.compile
        )
        self._build = BuildStage(
            self.constraints,
            dynamics,
            local=local,
            qp_tightening=self.qp_tightening,
            dtype=dtype,
            robust=robust,
        )
        self._generic = ConstraintGeneration(
            self.backend,
            self.backend_name,
            rounds=self.generation_rounds,
            tightening=self.qp_tightening,
            time_limit_s=self.time_limit_s,
        )
        own = getattr(self.backend, "solve_strategy", None)
        strategy = own(mode, n_agents=n_agents, compile=self.compile) if own else None
        self._strategy: SolveStrategy = strategy or self._generic
        self._certify = CertifyStage(
            self.constraints, local=local, intervention_tol=self.intervention_tol, dtype=dtype
        )
        pairs = PairIndex(n_agents, dtype=dtype)
        for k, v in pairs.tensors().items():
            self.register_buffer(f"_pairs_{k}", v)
        self._action_dtype: torch.dtype | None = None
        self._warned: set[str] = set()
        self._compiler = CompileCache(
            "CBFShield(compile=True): torch.compile of the {key!r} stage failed; running eager "
            "({error})"
        )
        for c in constraints:
            problem = c.check_dynamics(dynamics)
            if problem:
                warnings.warn(f"CBFShield: {problem}", stacklevel=2)

    @staticmethod
    def _robust_builders(
        constraints: list[ConstraintBuilder], disturbance: Disturbance, dynamics: DoubleIntegrator
    ) -> list[ConstraintBuilder]:
        """Copies of the builders with their prediction errors set from `disturbance`."""
        disturbance.check(dynamics.dt, dynamics.v_max)
        e_xi, e_v = disturbance.errors(dynamics.dt)
        errors = {"pair": 2.0 * e_xi, "agent": e_xi, "velocity": e_v, "none": 0.0}
        out = []
        for k, c in enumerate(constraints):
            if not isinstance(c, ConstraintBuilder):
                raise TypeError(
                    f"CBFShield(constraints[{k}]) must be a ConstraintBuilder, got {type(c).__name__}"
                )
            if c.disturbed not in errors:
                raise ValueError(
                    f"CBFShield(disturbance=...): constraint {c.name!r} ({type(c).__name__}) has no "
                    f"robust form (its `disturbed` is {c.disturbed!r}; accepted: {list(errors)})"
                )
            c = copy.deepcopy(c)
            c.set_error(errors[c.disturbed])
            out.append(c)
        return out

    @staticmethod
    def _resolve_backend(backend, settings, compile: bool):
        if not isinstance(backend, str):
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
        try:
            from safe_coverage.shield.backends import get_backend
        except ImportError as err:  # the registry module failed to import
            raise ImportError(
                f"CBFShield(backend={backend!r}) needs safe_coverage.shield.backends.get_backend, "
                f"which failed to import: {err}"
            ) from err
        settings = dict(settings or {})
        solver = get_backend(backend, **settings)
        key = getattr(solver, "compile_setting", None)
        if compile and key and key not in settings:  # compile the backend's kernels too
            solver = get_backend(backend, **settings, **{key: True})
        return backend, solver

    @classmethod
    def for_env(
        cls, env, mode: str = "joint", backend: str | Any = "torch", **kwargs: Any
    ) -> CBFShield:
        """The paper's shield built from `env.config` (duck-typed; `safe_coverage.shield.presets`).

        Reads `dt, v_max, u_max, uav_radius, comm_radius, near_radius,
        obstacle_safe_distance, sensing_radius, area_size, n_agents` and builds:
        collision (eq. 19, neighbours within R_c), connectivity on critical edges
        (eq. 18, Definition 1, Remark 2), obstacles within R_s (eq. 20, if the env has
        the obstacle key), the speed limit and the acceleration bound, and optionally
        the keep-inside-the-area barrier.

        `safety_margin` [m] keeps the barriers that far inside the env's limits
        (collision at `2 R_m + margin`, obstacles at `R_o + margin`, connectivity at
        `R_c - margin` with neighbours still counted up to `R_c`), so rounding of a
        float32 env state can never carry a pair across the env's own threshold.

        The keywords that are `ShieldSpec` fields make a spec (validated there), so
        `for_env(env, **kw)` is `from_spec(env, ShieldSpec(**kw))`.

        Args:
            env: an env with a `config` attribute (a `TransformedEnv` is unwrapped), or
                the config itself (a `CoverageConfig`).
            mode: `"joint"` or `"decentralized"`.
            backend: QP backend name or object.

        Keyword Args:
            eta: one rate for every barrier, or `{builder name: eta}` (names:
                `collision`, `connectivity`, `obstacle`, `boundary`; others keep 0.5).
            boundary: add `BoundaryBuilder` for `[0, area_size]^2`.
            boundary_margin: its wall distance [m].
            sides: polygon rows of the speed / acceleration discs in the QP.
            connectivity_edges: `"critical"` (paper), `"all"` or `"mst"` (the
                minimum spanning forest of the current graph).
            triangle_rule: Remark 2's edge selection.
            connectivity_linearization: `"conservative"` (chord fan, default) or
                `"tangent"` (the paper's); see `ConnectivityBuilder`.
            connectivity_chords: chords per side of the conservative fan.
            safety_margin: see above.
            **kwargs: the other `ShieldSpec` fields (`intervention_penalty`,
                `disturbance`, `time_limit_s`, `compile`, `backend_settings`) and any
                other `CBFShield` keyword (keys, tolerances); `n_agents` sets the team
                size (default: the config's). With `disturbance=Disturbance(...)` the
                barriers also keep the position error of the true positions
                (`presets.coverage_builders`) and a position bound the env's start state
                cannot clear is refused (`presets.check_start`).

        Examples:
            >>> shield = CBFShield.for_env(env, mode="decentralized")  # doctest: +SKIP
            >>> env = TransformedEnv(env, shield)  # doctest: +SKIP
        """
        from safe_coverage.shield.spec import ShieldSpec

        fields = set(ShieldSpec.option_names())
        spec = ShieldSpec(
            mode=mode, backend=backend, **{k: v for k, v in kwargs.items() if k in fields}
        )
        options = {k: v for k, v in kwargs.items() if k not in fields}
        return shield_from_spec(cls, env, spec, **options)

    @classmethod
    def from_spec(cls, env, spec, **kwargs: Any) -> CBFShield:
        """The paper's shield for `env` (or a config) with the options of a `ShieldSpec`.

        Args:
            env: an env with a `config`, or the config itself (`for_env`).
            spec: a `ShieldSpec`.
            **kwargs: the shield's TensorDict keys and tolerances (`CBFShield`'s other
                keywords), and `n_agents` (the team size, default: the config's).

        Raises:
            TypeError: `spec` is not a `ShieldSpec`, or `kwargs` sets one of its fields.

        Examples:
            >>> from safe_coverage.envs import CoverageConfig
            >>> from safe_coverage.shield import ShieldSpec
            >>> CBFShield.from_spec(CoverageConfig(), ShieldSpec(mode="decentralized")).mode
            'decentralized'
        """
        from safe_coverage.shield.spec import ShieldSpec

        if not isinstance(spec, ShieldSpec):
            raise TypeError(
                f"CBFShield.from_spec(spec=...) must be a ShieldSpec, got {type(spec).__name__}"
            )
        clash = sorted(set(kwargs) & set(ShieldSpec.option_names()))
        if clash:
            raise TypeError(
                f"CBFShield.from_spec: {clash} are ShieldSpec fields; set them on the spec"
            )
        return cls.for_env(env, **spec.kwargs(), **kwargs)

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
        """Validate the state, flatten the leading dims: `x, v [B, N, 2]`, `obs [B, K, 2]`."""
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
        return self._build.state(x, v, obs, self._pairs(), nominal)

    def make_state(
        self,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None = None,
        nominal: Tensor | None = None,
        pending: Tensor | None = None,
    ) -> ShieldState:
        """Flatten the leading dims and build the `ShieldState` (compute dtype; with an
        actuation delay, of the state the `pending` action produces)."""
        x, v, obs = self._flatten(position, velocity, obstacles)
        return self._state(*self._delayed(x, v, pending), obs, nominal)

    def _delayed(self, x: Tensor, v: Tensor, pending: Tensor | None) -> tuple[Tensor, Tensor]:
        r"""With an actuation delay: the state the pending action produces, the one the
        certified action will be applied from,
        $\hat x = x + \Delta t\, v$, $\hat v = v + \Delta t\, u_{pending}$ (non-finite
        pending entries count as the stop action)."""
        if not self.delay:
            return x, v
        if pending is None:
            raise ValueError(
                f"CBFShield(disturbance=Disturbance(delay=True)) needs the pending action "
                f"(`pending=` of filter, key {self.pending_key!r} of the tensordict)"
            )
        if pending.shape[-2:] != (self.n_agents, 2) or math.prod(pending.shape[:-2]) != x.shape[0]:
            raise ValueError(
                f"CBFShield: the pending action {self.pending_key!r} must be [..., n_agents="
                f"{self.n_agents}, 2] like the position, got {tuple(pending.shape)}"
            )
        p = pending.reshape(x.shape).to(device=x.device, dtype=x.dtype)
        dt = self.dynamics.dt
        p = torch.where(torch.isfinite(p), p, v * (-1.0 / dt))
        return x + dt * v, v + dt * p

    def filter(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None = None,
        pending: Tensor | None = None,
    ) -> ShieldOutput:
        """Shield a nominal action (no TensorDict needed): build -> solve -> certify.

        Args:
            action: `[..., N, 2]` nominal accelerations.
            position: `[..., N, 2]`.
            velocity: `[..., N, 2]`.
            obstacles: `[..., K, 2]` or `[K, 2]` (shared), or `None`.
            pending: with an actuation delay (`Disturbance(delay=True)`), `[..., N, 2]` the
                action the env applies at its next step; the returned action is certified
                for the state that one produces (it is applied one step later).

        Returns:
            `ShieldOutput`.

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
        tol = unsafe_tolerance(self.unsafe_tol, position.dtype, velocity.dtype)
        x, v, obs = self._flatten(position, velocity, obstacles)
        x, v = self._delayed(x, v, pending)
        B, N = x.shape[0], self.n_agents
        u_raw = action.reshape(B, N, 2)
        local = self.mode == "decentralized"
        strategy = self._strategy_for(B * N if local else B)
        t1 = time.perf_counter()
        state = None
        if self.compile:  # build (and the strategy's start) in one graph
            screen, start, post = self._kernel("prepare", self._front_flat)(
                x, v, obs, u_raw, tol, strategy
            )
        else:
            state = self._state(x, v, obs)
            screen, start, post = self._front(state, u_raw, tol, strategy, in_graph=False)
        self._report_unsafe(screen.unsafe)
        t2 = time.perf_counter()
        solved = strategy.solve(start, self._warn_once)
        t3 = time.perf_counter()
        if post is not None and not solved.report.qp_continued and not bool(post.pending):
            pass  # the graph's certificate stands: nothing to redo
        elif self.compile and local:
            post = self._kernel("finish", self._certify_flat)(
                x, v, obs, u_raw, screen, solved.action, solved.solved
            )
        else:  # joint: eager certifies faster (the graph bottleneck only where needed)
            state = state if state is not None else self._state(x, v, obs)
            post = self._certify(state, u_raw, screen, solved.action, solved.solved)
        info = solved.report.as_info()
        info["time_build"] = t2 - t1
        info["time_qp"] = t3 - t2
        info["time_certify"] = time.perf_counter() - t3
        info["pass_through"] = screen.passed
        info["unsafe"] = screen.unsafe.any(-1) if local else screen.unsafe
        info["alpha"] = post.alpha
        if local:
            info["fallback_agent"] = post.fallback_agent
        info["time"] = time.perf_counter() - t0
        return ShieldOutput(
            action=post.action.reshape(action.shape),
            correction=post.correction.reshape(*lead, N, 1),
            intervened=post.intervened.reshape(*lead, N, 1),
            fallback=post.fallback.reshape(*lead, 1),
            info=info,
        )

    def _strategy_for(self, n_problems: int) -> SolveStrategy:
        """The backend's strategy where it serves this many problems, else the generic one."""
        return self._strategy if self._strategy.applies(n_problems) else self._generic

    def _front(
        self,
        state: ShieldState,
        u_raw: Tensor,
        tol: float,
        strategy: SolveStrategy,
        in_graph: bool,
    ) -> tuple[Screen, Any, Outcome | None]:
        """Build, the strategy's start, and (in the graph, if the strategy asks) the
        certificate of its answer without the line search."""
        built = self._build(state, u_raw, tol)
        start = strategy.start(built.problems, in_graph=in_graph)
        post = None
        if in_graph and strategy.certifies_in_graph:  # the line search is rarely needed
            post = self._certify(
                state, u_raw, built.screen, *strategy.answer(start), pull_back=False
            )
        return built.screen, start, post

    def _front_flat(self, x, v, obs, u_raw, tol, strategy):
        return self._front(self._state(x, v, obs), u_raw, tol, strategy, in_graph=True)

    def _certify_flat(self, x, v, obs, u_raw, screen, u_qp, solved) -> Outcome:
        return self._certify(self._state(x, v, obs), u_raw, screen, u_qp, solved)

    def _kernel(self, name: str, fn):
        """`fn` compiled with `torch.compile` on first use (cached per shield); eager, with
        one warning, if compilation fails."""
        return self._compiler.get(name, fn, cpu=self._pairs_i.device.type == "cpu")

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

    def build_qp(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None = None,
        pending: Tensor | None = None,
    ) -> QPProblem:
        """The full projection QP the shield solves (before its exact row pruning).

        Joint mode: `B` problems over `2N` inputs; decentralized: `B * N` problems
        over 2 inputs (agent-major within an env). Non-finite nominals are replaced by
        the stop action, as in `filter`. Rows are unit-norm and tightened (`pending`:
        as in `filter`).
        """
        state = self.make_state(position, velocity, obstacles, pending=pending)
        B, N = state.batch_size, state.n_agents
        u = action.reshape(B, N, 2).to(self.compute_dtype)
        u = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, state.u_stop)
        return self._build.qp(state, u)

    def violations(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None = None,
        pending: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Exact joint check of an executed action: `(max violation [B], graph broken [B])`.

        Evaluates every builder's exact condition jointly (whatever the mode; robust
        margins included) and the joint requirement (connected predicted graph); for
        measuring decentralized mode.
        """
        state = self.make_state(position, velocity, obstacles, pending=pending)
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
        pending = self._get(tensordict, self.pending_key, "pending action") if self.delay else None
        out = self.filter(action, position, velocity, obstacles, pending)
        tensordict.set(self.action_key, out.action)
        tensordict.set(self.safe_action_key, out.action)
        tensordict.set(self.correction_key, out.correction)
        tensordict.set(self.intervened_key, out.intervened)
        tensordict.set(self.fallback_key, out.fallback)
        self._last_info = out.info
        return tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        # `tensordict` is the (shallow-cloned) input the inverse pass wrote into; move the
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
        self._action_dtype = delivered_dtype(leaf.dtype)
        return action_spec

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        keys = _key_list(observation_spec)
        for key, what in ((self.position_key, "position_key"), (self.velocity_key, "velocity_key")):
            if key not in keys:
                raise KeyError(
                    f"CBFShield: {what} {key!r} is not in the observation spec; available: {keys}"
                )
        if self.delay and self.pending_key not in keys:
            raise KeyError(
                f"CBFShield(disturbance=Disturbance(delay=True)): pending_key {self.pending_key!r} is "
                f"not in the observation spec (an env with an actuation delay reports the action it "
                f"applies next); available: {keys}"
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
            dtype = delivered_dtype(dtype or pos.dtype)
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
