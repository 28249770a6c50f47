"""The arguments of `CBFShield`, checked and resolved once, at construction.

`resolve(constraints, **keywords)` turns the transform's keywords into one frozen
`ShieldOptions`: the builders (robust copies of them under an active `Disturbance`), the
backend (a registry name resolved through `safe_coverage.shield.backends`, its kernels
compiled too with `compile=True`), the numbers (checked by `_checks`) and the TensorDict
keys (`ShieldKeys`: the outputs default to siblings of the action key). Every error names
the keyword and what it accepts. Nothing here touches a tensor: the stages are built from
the options by `safe_coverage.shield.pipeline`, the specs by the transform.

Examples:
    >>> from safe_coverage.shield import CollisionBuilder, DoubleIntegrator
    >>> options = resolve([CollisionBuilder(0.2)], dynamics=DoubleIntegrator(0.5, 1.0, 2.0),
    ...                   n_agents=4, mode="decentralized")
    >>> options.keys.safe_action, options.backend_name
    (('agents', 'action_safe'), 'torch')
    >>> resolve([], dynamics=DoubleIntegrator(0.5, 1.0, 2.0), n_agents=4, mode="central")
    Traceback (most recent call last):
    ...
    ValueError: CBFShield(mode='central'); accepted values: ['joint', 'decentralized']
"""

from __future__ import annotations

import copy
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from tensordict.utils import NestedKey, unravel_key

from safe_coverage.shield._checks import check_int, check_positive
from safe_coverage.shield.constraints import ConstraintBuilder
from safe_coverage.shield.constraints.neighbours import check_pairs
from safe_coverage.shield.disturbance import Disturbance
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.solve import SolveStrategy

__all__ = ["MODES", "ShieldKeys", "ShieldOptions", "resolve", "resolve_backend", "robust_builders"]

#: `generation_rounds=None` in joint mode with sparse pairs: rounds of constraint generation
#: before every kept row (docs/backends.md, "Large teams, joint mode").
SPARSE_JOINT_ROUNDS = 4

MODES = ("joint", "decentralized")


def _sibling(key: NestedKey, name: str) -> NestedKey:
    key = unravel_key(key)
    return (*key[:-1], name) if isinstance(key, tuple) else name


@dataclass(frozen=True)
class ShieldKeys:
    """Where the shield reads and writes (each an unravelled `NestedKey`).

    Attributes:
        action: the nominal action `[..., N, 2]`, overwritten with the executed one.
        position, velocity: the state `[..., N, 2]`.
        obstacle: the obstacle centres `[..., K, 2]`, or `None`.
        safe_action, correction, intervened: the per-agent outputs.
        fallback: the per-env output.
        reward: where the intervention penalty is added.
        pending: the action an env with an actuation delay applies next.
    """

    action: NestedKey
    position: NestedKey
    velocity: NestedKey
    obstacle: NestedKey | None
    safe_action: NestedKey
    correction: NestedKey
    intervened: NestedKey
    fallback: NestedKey
    reward: NestedKey
    pending: NestedKey

    @property
    def outputs(self) -> tuple[NestedKey, ...]:
        """The four output keys, in the order the transform writes them."""
        return (self.safe_action, self.correction, self.intervened, self.fallback)


@dataclass(frozen=True)
class ShieldOptions:
    """`CBFShield`'s keywords, resolved (`resolve` documents each).

    The transform exposes every field as an attribute of the same name, but `keys` (each
    key as `<name>_key`: `action_key`, `safe_action_key`, ...), `needs_obstacles` and
    `strategy`; the pipeline's stages are built from them once.

    Attributes:
        constraints: the builders, in a `ModuleList` (robust copies under a disturbance).
        backend_name, backend: the registry name (or the object's `name`) and the solver.
        strategy: the backend's own `SolveStrategy` for this shield (asked once,
            `QPBackend.solve_strategy`), or `None`: constraint generation over `solve`.
        disturbance: an active `Disturbance`, else `None`.
        delay: the disturbance has an actuation delay (the pending action is read).
        needs_obstacles: an obstacle key is set and a builder `reads_obstacles`.
        compute_dtype: the internal dtype (`torch.float64`).
        pairs: the resolved pair rule (`"dense"`, `"exact"` or `"one_step"`;
            `constraints.neighbours.check_pairs`): with `"dense"` the transform holds the
            `PairIndex` of every pair, otherwise no dense index exists.
    """

    constraints: torch.nn.ModuleList
    dynamics: DoubleIntegrator
    n_agents: int
    mode: str
    backend_name: str
    backend: Any
    strategy: SolveStrategy | None
    intervention_penalty: float
    qp_tightening: float
    unsafe_tol: float | None
    intervention_tol: float
    generation_rounds: int
    time_limit_s: float | None
    compute_dtype: torch.dtype
    compile: bool
    disturbance: Disturbance | None
    delay: bool
    keys: ShieldKeys
    needs_obstacles: bool
    pairs: str = "dense"


def resolve(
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
    generation_rounds: int | None = None,
    dtype: torch.dtype = torch.float64,
    compile: bool = False,
    disturbance: Disturbance | None = None,
    pending_key: NestedKey = ("agents", "action_pending"),
    time_limit_s: float | None = None,
    pairs: str = "auto",
) -> ShieldOptions:
    """`CBFShield`'s keywords (the same names and defaults), checked and resolved.

    Warns (once per builder) where a builder finds the dynamics outside its
    assumptions (`ConstraintBuilder.check_dynamics`).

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
            those the answer violates. Exact; `0` solves with every row at once. `None`:
            1, and `SPARSE_JOINT_ROUNDS` in joint mode with sparse pairs (there the last
            round's every kept row is thousands of rows, most of them the agents' input
            and speed polygons; the rows that matter are found in one or two rounds). (A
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
        pairs: the pair structure (docs/shield.md, "Which pairs the shield keeps"):
            `"auto"` (default: `"dense"` up to `DENSE_MAX_AGENTS` = 64 agents and in joint
            mode, `"exact"` above it in decentralized mode), `"dense"` (every pair, a
            `PairIndex`; refused above 256 agents), `"exact"` (only the pairs whose rows an
            admissible action can make active: the same safe action as `"dense"`) or
            `"one_step"` (only the pairs one step can bring into contact: safe, the action
            may change). Sparse pairs are decentralized only, refuse `compile=True` (the
            slot count changes from step to step, so would the graph) and the joint check
            `CBFShield.violations`.

    Returns:
        `ShieldOptions`.

    Raises:
        ValueError / TypeError: the first bad keyword, named with what it accepts.
    """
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
        constraints = robust_builders(constraints, disturbance, dynamics)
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
    keys = ShieldKeys(
        action=action_key,
        position=unravel_key(position_key),
        velocity=unravel_key(velocity_key),
        obstacle=None if obstacle_key is None else unravel_key(obstacle_key),
        safe_action=unravel_key(safe_action_key or _sibling(action_key, "action_safe")),
        correction=unravel_key(correction_key or _sibling(action_key, "shield_correction")),
        intervened=unravel_key(intervened_key or _sibling(action_key, "shield_intervened")),
        fallback=unravel_key(fallback_key),
        reward=unravel_key(reward_key),
        pending=unravel_key(pending_key),
    )
    outs = list(keys.outputs)
    if len(set(outs)) != 4 or action_key in outs:
        raise ValueError(
            f"CBFShield output keys must be distinct from each other and from action_key, got {outs}"
        )
    try:
        rule = check_pairs(pairs, constraints, n_agents, mode)
    except ValueError as err:
        raise ValueError(f"CBFShield: {err}") from None
    if generation_rounds is None:
        generation_rounds = SPARSE_JOINT_ROUNDS if mode == "joint" and rule != "dense" else 1
    generation_rounds = check_int("CBFShield", "generation_rounds", generation_rounds, minimum=0)
    if compile and rule != "dense":
        raise ValueError(
            f"CBFShield(compile=True) runs the dense pair structure only, got pairs={pairs!r} "
            f"(resolved to {rule!r} for n_agents={n_agents}, mode={mode!r}); use compile=False "
            "(the sparse slots change size every step)"
        )
    backend_name, solver = resolve_backend(backend, backend_settings, bool(compile))
    own = getattr(solver, "solve_strategy", None)  # may refuse the shield (ValueError)
    strategy = own(mode, n_agents=n_agents, compile=bool(compile)) if own else None
    options = ShieldOptions(
        constraints=torch.nn.ModuleList(constraints),
        dynamics=dynamics,
        n_agents=n_agents,
        mode=mode,
        backend_name=backend_name,
        backend=solver,
        strategy=strategy,
        intervention_penalty=float(intervention_penalty),
        qp_tightening=float(qp_tightening),
        unsafe_tol=None if unsafe_tol is None else float(unsafe_tol),
        intervention_tol=float(intervention_tol),
        generation_rounds=generation_rounds,
        time_limit_s=time_limit_s,
        compute_dtype=dtype,
        compile=bool(compile),
        disturbance=disturbance,
        delay=disturbance is not None and disturbance.delay,
        keys=keys,
        needs_obstacles=keys.obstacle is not None and any(c.reads_obstacles for c in constraints),
        pairs=rule,
    )
    for c in constraints:
        problem = c.check_dynamics(dynamics)
        if problem:
            warnings.warn(f"CBFShield: {problem}", stacklevel=3)
    return options


def robust_builders(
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


def resolve_backend(
    backend: str | Any, settings: Mapping[str, Any] | None, compile: bool
) -> tuple[str, Any]:
    """`(name, solver)` of a registry name or a solver object (`.solve(QPProblem)`)."""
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
