r"""The shield on plain tensors: build -> solve -> certify, what `CBFShield.filter` runs.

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

`ShieldPipeline` holds one shield's stages, built once from its resolved options
(`safe_coverage.shield.construct.ShieldOptions`), and runs them on `[..., N, 2]` tensors:
it checks and flattens the inputs, applies an actuation delay, runs the stages (the pure
ones through `torch.compile` with `compile=True`), times them and reports unsafe states
(one warning per shield). It reads no TensorDict and owns no tensor: the agent-pair index
is the transform's buffers, handed in per call as `pairs(device)` (`None` with the sparse
pair structure, `pairs="exact"` / `"one_step"`, whose neighbours are searched per step).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from safe_coverage.shield import certificate as cert
from safe_coverage.shield._compile import CompileCache
from safe_coverage.shield.build import BuildStage, Screen, unsafe_tolerance
from safe_coverage.shield.certify import CertifyStage, Outcome
from safe_coverage.shield.constraints import PairIndex, ShieldState
from safe_coverage.shield.construct import ShieldOptions
from safe_coverage.shield.qp import QPProblem
from safe_coverage.shield.solve import ConstraintGeneration, SolveStrategy

__all__ = ["ShieldPipeline", "ShieldOutput", "PairsOn"]

#: `pairs(device) -> PairIndex | None`: the agent-pair index on the inputs' device (`None`
#: with sparse pairs).
PairsOn = Callable[[torch.device], PairIndex | None]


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
        fallback: `[..., 1]` bool, the certificate had to act (see
            `safe_coverage.shield.transform`).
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


class ShieldPipeline:
    """The stages of one shield and the tensor-level API `CBFShield` delegates to.

    Args:
        options: the resolved keywords (`construct.resolve`); the builders are the
            transform's own `ModuleList`, so moving the transform moves them.

    Every method takes `pairs`, the agent-pair index on a device (`PairsOn`).

    Examples:
        >>> from safe_coverage.shield import CollisionBuilder, DoubleIntegrator
        >>> from safe_coverage.shield.constraints import PairIndex
        >>> from safe_coverage.shield.construct import resolve
        >>> options = resolve([CollisionBuilder(0.2)], dynamics=DoubleIntegrator(0.5, 1.0, 2.0),
        ...                   n_agents=2)
        >>> pipeline = ShieldPipeline(options)
        >>> x = torch.tensor([[[0.0, 0.0], [1.0, 0.0]]])  # two UAVs 1 m apart, at rest
        >>> u = torch.tensor([[[2.0, 0.0], [-2.0, 0.0]]])  # flying head-on
        >>> out = pipeline.filter(u, x, torch.zeros_like(x), None, None,
        ...                       pairs=lambda device: PairIndex(2, device))
        >>> out.action[0, :, 0], bool(out.intervened.all()), bool(out.fallback.any())
        (tensor([ 0.4200, -0.4200]), True, False)
    """

    def __init__(self, options: ShieldOptions) -> None:
        o = self.options = options
        local = o.mode == "decentralized"
        self._build = BuildStage(
            o.constraints,
            o.dynamics,
            local=local,
            qp_tightening=o.qp_tightening,
            dtype=o.compute_dtype,
            robust=any(c.error > 0 for c in o.constraints),
            pairs=o.pairs,
            n_agents=o.n_agents,
        )
        self._generic = ConstraintGeneration(
            o.backend,
            o.backend_name,
            rounds=o.generation_rounds,
            tightening=o.qp_tightening,
            time_limit_s=o.time_limit_s,
        )
        self.strategy: SolveStrategy = o.strategy or self._generic
        self._certify = CertifyStage(
            o.constraints, local=local, intervention_tol=o.intervention_tol, dtype=o.compute_dtype
        )
        self._warned: set[str] = set()
        self.compiler = CompileCache(
            "CBFShield(compile=True): torch.compile of the {key!r} stage failed; running eager "
            "({error})"
        )

    # ------------------------------------------------------------------------------------
    # the tensor-level API (documented on `CBFShield`)
    # ------------------------------------------------------------------------------------
    def filter(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None,
        pending: Tensor | None,
        *,
        pairs: PairsOn,
    ) -> ShieldOutput:
        """`CBFShield.filter`: build -> solve -> certify."""
        t0 = time.perf_counter()
        o = self.options
        if action.shape != position.shape:
            raise ValueError(
                f"CBFShield: {o.keys.action!r} must have the shape of {o.keys.position!r} "
                f"{tuple(position.shape)}, got {tuple(action.shape)}"
            )
        lead = action.shape[:-2]
        tol = unsafe_tolerance(o.unsafe_tol, position.dtype, velocity.dtype)
        x, v, obs, index = self._flatten(position, velocity, obstacles, pairs)
        x, v = self._delayed(x, v, pending)
        B, N = x.shape[0], o.n_agents
        u_raw = action.reshape(B, N, 2)
        local = o.mode == "decentralized"
        strategy = self.strategy_for(B * N if local else B)
        cpu = x.device.type == "cpu"
        t1 = time.perf_counter()
        state = None
        if o.compile:  # build (and the strategy's start) in one graph
            screen, start, post = self._kernel("prepare", self._front_flat, cpu)(
                x, v, obs, index, u_raw, tol, strategy
            )
        else:
            state = self._state(x, v, obs, index)
            screen, start, post = self._front(state, u_raw, tol, strategy, in_graph=False)
        self._report_unsafe(screen.unsafe)
        t2 = time.perf_counter()
        solved = strategy.solve(start, self._warn_once)
        t3 = time.perf_counter()
        if post is not None and not solved.report.qp_continued and not bool(post.pending):
            pass  # the graph's certificate stands: nothing to redo
        elif o.compile and local:
            post = self._kernel("finish", self._certify_flat, cpu)(
                x, v, obs, index, u_raw, screen, solved.action, solved.solved
            )
        else:  # joint: eager certifies faster (the graph bottleneck only where needed)
            state = state if state is not None else self._state(x, v, obs, index)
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

    def make_state(
        self,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None,
        nominal: Tensor | None,
        pending: Tensor | None,
        *,
        pairs: PairsOn,
    ) -> ShieldState:
        """`CBFShield.make_state`: the flat `ShieldState` (of the delayed state)."""
        x, v, obs, index = self._flatten(position, velocity, obstacles, pairs)
        return self._state(*self._delayed(x, v, pending), obs, index, nominal)

    def build_qp(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None,
        pending: Tensor | None,
        *,
        pairs: PairsOn,
    ) -> QPProblem:
        """`CBFShield.build_qp`: the full projection QP (non-finite nominals stopped)."""
        state = self.make_state(position, velocity, obstacles, None, pending, pairs=pairs)
        B, N = state.batch_size, state.n_agents
        u = action.reshape(B, N, 2).to(self.options.compute_dtype)
        u = torch.where(torch.isfinite(u).all(-1, keepdim=True), u, state.u_stop)
        return self._build.qp(state, u)

    def violations(
        self,
        action: Tensor,
        position: Tensor,
        velocity: Tensor,
        obstacles: Tensor | None,
        pending: Tensor | None,
        *,
        pairs: PairsOn,
    ) -> tuple[Tensor, Tensor]:
        """`CBFShield.violations`: `(max violation [B], graph broken [B])`, jointly."""
        o = self.options
        if o.pairs != "dense":
            raise ValueError(
                f"CBFShield.violations checks every pair jointly and needs pairs='dense' (up to "
                f"256 agents), this shield has pairs={o.pairs!r}; its own decentralized "
                "certificate is filter()'s fallback and info['alpha'], build_qp() and "
                "make_state() work with sparse pairs"
            )
        state = self.make_state(position, velocity, obstacles, None, pending, pairs=pairs)
        u = action.reshape(state.batch_size, o.n_agents, 2).to(o.compute_dtype)
        state.nominal = u
        return cert.joint_violation(list(o.constraints), state, u)

    # ------------------------------------------------------------------------------------
    # inputs
    # ------------------------------------------------------------------------------------
    def _flatten(
        self, position: Tensor, velocity: Tensor, obstacles: Tensor | None, pairs: PairsOn
    ) -> tuple[Tensor, Tensor, Tensor, PairIndex | None]:
        """Validate the state, flatten the leading dims: `x, v [B, N, 2]`, `obs [B, K, 2]`,
        and the pair index on their device (`None`: sparse pairs)."""
        o, keys = self.options, self.options.keys
        N = o.n_agents
        if position.shape[-2:] != (N, 2):
            raise ValueError(
                f"CBFShield: {keys.position!r} must be [..., n_agents={N}, 2], got {tuple(position.shape)}"
            )
        if velocity.shape != position.shape:
            raise ValueError(
                f"CBFShield: {keys.velocity!r} must have the shape of {keys.position!r} "
                f"{tuple(position.shape)}, got {tuple(velocity.shape)}"
            )
        lead = position.shape[:-2]
        B = math.prod(lead)
        cd, dev = o.compute_dtype, position.device
        x = position.reshape(B, N, 2).to(cd)
        v = velocity.reshape(B, N, 2).to(cd)
        if obstacles is None:
            obs = x.new_zeros(B, 0, 2)
        else:
            if obstacles.shape[-1] != 2:
                raise ValueError(
                    f"CBFShield: {keys.obstacle!r} must be [..., K, 2], got {tuple(obstacles.shape)}"
                )
            if obstacles.dim() == 2:
                obstacles = obstacles.expand(*lead, *obstacles.shape)
            obs = obstacles.reshape(B, obstacles.shape[-2], 2).to(device=dev, dtype=cd)
        return x, v, obs, pairs(dev)

    def _delayed(self, x: Tensor, v: Tensor, pending: Tensor | None) -> tuple[Tensor, Tensor]:
        r"""With an actuation delay: the state the pending action produces, the one the
        certified action will be applied from,
        $\hat x = x + \Delta t\, v$, $\hat v = v + \Delta t\, u_{pending}$ (non-finite
        pending entries count as the stop action)."""
        o = self.options
        if not o.delay:
            return x, v
        if pending is None:
            raise ValueError(
                f"CBFShield(disturbance=Disturbance(delay=True)) needs the pending action "
                f"(`pending=` of filter, key {o.keys.pending!r} of the tensordict)"
            )
        if pending.shape[-2:] != (o.n_agents, 2) or math.prod(pending.shape[:-2]) != x.shape[0]:
            raise ValueError(
                f"CBFShield: the pending action {o.keys.pending!r} must be [..., n_agents="
                f"{o.n_agents}, 2] like the position, got {tuple(pending.shape)}"
            )
        p = pending.reshape(x.shape).to(device=x.device, dtype=x.dtype)
        dt = o.dynamics.dt
        p = torch.where(torch.isfinite(p), p, v * (-1.0 / dt))
        return x + dt * v, v + dt * p

    def _state(
        self,
        x: Tensor,
        v: Tensor,
        obs: Tensor,
        pairs: PairIndex | None,
        nominal: Tensor | None = None,
    ) -> ShieldState:
        return self._build.state(x, v, obs, pairs, nominal)

    # ------------------------------------------------------------------------------------
    # the stages
    # ------------------------------------------------------------------------------------
    def strategy_for(self, n_problems: int) -> SolveStrategy:
        """The backend's strategy where it serves this many problems, else the generic one."""
        return self.strategy if self.strategy.applies(n_problems) else self._generic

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

    def _front_flat(self, x, v, obs, pairs, u_raw, tol, strategy):
        return self._front(self._state(x, v, obs, pairs), u_raw, tol, strategy, in_graph=True)

    def _certify_flat(self, x, v, obs, pairs, u_raw, screen, u_qp, solved) -> Outcome:
        return self._certify(self._state(x, v, obs, pairs), u_raw, screen, u_qp, solved)

    def _kernel(self, name: str, fn, cpu: bool):
        """`fn` compiled with `torch.compile` on first use (cached per shield); eager, with
        one warning, if compilation fails."""
        return self.compiler.get(name, fn, cpu=cpu)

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
