r"""The CBF shield as a TorchRL transform (paper Section IV-C, eq. 17-23).

`CBFShield` owns the TensorDict side: its keys, the specs, the inverse pass
(`_inv_call`), the outputs' move to `"next"` with the intervention penalty (`_step`) and
their reset values (`_reset`). Its keywords are checked and resolved by
`safe_coverage.shield.construct`; the three stages (build -> solve -> certify) run on plain
tensors in `safe_coverage.shield.pipeline`.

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

import dataclasses
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torch import Tensor
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs.transforms import Transform

from safe_coverage.shield.certify import delivered_dtype
from safe_coverage.shield.constraints import ConstraintBuilder, PairIndex, ShieldState
from safe_coverage.shield.construct import MODES, resolve
from safe_coverage.shield.disturbance import Disturbance
from safe_coverage.shield.dynamics import DoubleIntegrator
from safe_coverage.shield.pipeline import ShieldOutput, ShieldPipeline
from safe_coverage.shield.presets import shield_from_spec
from safe_coverage.shield.qp import QPProblem
from safe_coverage.shield.solve import SolveStrategy

__all__ = ["CBFShield", "ShieldOutput", "MODES"]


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

    Its keywords -- `dynamics` and `n_agents` (required), `mode`, `backend`,
    `backend_settings`, the TensorDict keys (`action_key`, `position_key`, `velocity_key`,
    `obstacle_key`, the outputs' `safe_action_key`, `correction_key`, `intervened_key`,
    `fallback_key`, `reward_key`, `pending_key`), `intervention_penalty`,
    `qp_tightening`, `unsafe_tol`, `intervention_tol`, `generation_rounds`, `dtype`,
    `compile`, `disturbance`, `time_limit_s` and `pairs` -- are those of
    `safe_coverage.shield.construct.resolve`, which documents and checks each (same
    names, same defaults, same errors).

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
        generation_rounds: int | None = None,
        dtype: torch.dtype = torch.float64,
        compile: bool = False,
        disturbance: Disturbance | None = None,
        pending_key: NestedKey = ("agents", "action_pending"),
        time_limit_s: float | None = None,
        pairs: str = "auto",
    ) -> None:
        options = resolve(
            constraints,
            dynamics=dynamics,
            n_agents=n_agents,
            mode=mode,
            backend=backend,
            backend_settings=backend_settings,
            action_key=action_key,
            position_key=position_key,
            velocity_key=velocity_key,
            obstacle_key=obstacle_key,
            safe_action_key=safe_action_key,
            correction_key=correction_key,
            intervened_key=intervened_key,
            fallback_key=fallback_key,
            reward_key=reward_key,
            intervention_penalty=intervention_penalty,
            qp_tightening=qp_tightening,
            unsafe_tol=unsafe_tol,
            intervention_tol=intervention_tol,
            generation_rounds=generation_rounds,
            dtype=dtype,
            compile=compile,
            disturbance=disturbance,
            pending_key=pending_key,
            time_limit_s=time_limit_s,
            pairs=pairs,
        )
        keys = options.keys
        super().__init__(
            in_keys=[], out_keys=[], in_keys_inv=[keys.action], out_keys_inv=[keys.action]
        )
        for f in dataclasses.fields(keys):  # action_key, position_key, ...
            setattr(self, f"{f.name}_key", getattr(keys, f.name))
        for f in dataclasses.fields(options):  # constraints (a ModuleList), dynamics, ...
            if f.name not in ("keys", "needs_obstacles", "strategy"):
                setattr(self, f.name, getattr(options, f.name))
        self._needs_obstacles = options.needs_obstacles
        # where the transform's tensors live (not saved): the device check of `_pairs_on`
        self.register_buffer("_device_probe", torch.zeros(0), persistent=False)
        self._pair_names: tuple[str, ...] = ()
        if options.pairs == "dense":  # sparse pairs: no dense index, neighbours per step
            index = PairIndex(options.n_agents, dtype=options.compute_dtype)
            self._pair_names = tuple(index.tensors())
            for k, v in index.tensors().items():
                self.register_buffer(f"_pairs_{k}", v)
        self._action_dtype: torch.dtype | None = None
        self._pipeline = ShieldPipeline(options)

    @classmethod
    def for_env(
        cls, env, mode: str = "joint", backend: str | Any = "torch", **kwargs: Any
    ) -> CBFShield:
        """The paper's shield built from `env.config` (duck-typed; `safe_coverage.shield.presets`).

        The preset reads the config's radii and bounds and builds the barriers (listed
        there: eq. 18-20, the speed limit, the acceleration bound, optionally the area's
        walls), `safety_margin` [m] inside the env's limits (`presets.coverage_builders`).

        The keywords that are `ShieldSpec` fields make a spec (validated there), so
        `for_env(env, **kw)` is `from_spec(env, ShieldSpec(**kw))`.

        Args:
            env: an env with a `config` attribute (a `TransformedEnv` is unwrapped), or
                the config itself (a `CoverageConfig`).
            mode: `"joint"` or `"decentralized"`.
            backend: QP backend name or object.

        Keyword Args:
            **kwargs: the `ShieldSpec` fields (documented there: `eta`, `boundary`,
                `boundary_margin`, `sides`, the connectivity options, `safety_margin`,
                `intervention_penalty`, `disturbance`, `time_limit_s`,
                `compile`, `backend_settings`) and any other `CBFShield` keyword (keys,
                tolerances); `n_agents` sets the team size (default: the config's). With
                `disturbance=Disturbance(...)` the barriers also keep the position error
                of the true positions (`presets.coverage_builders`) and a position bound
                the env's start state cannot clear is refused (`presets.check_start`).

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
    # the tensor-level API (`safe_coverage.shield.pipeline` runs it)
    # ------------------------------------------------------------------------------------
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
        return self._pipeline.filter(
            action, position, velocity, obstacles, pending, pairs=self._pairs_on
        )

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
        return self._pipeline.make_state(
            position, velocity, obstacles, nominal, pending, pairs=self._pairs_on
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
        as in `filter`). With sparse pairs (decentralized) the rows are those of the
        step's kept pairs (padding slots inactive).
        """
        return self._pipeline.build_qp(
            action, position, velocity, obstacles, pending, pairs=self._pairs_on
        )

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
        measuring decentralized mode. Needs `pairs="dense"` (every pair is read): a
        shield with sparse pairs raises `ValueError` naming what works there.
        """
        return self._pipeline.violations(
            action, position, velocity, obstacles, pending, pairs=self._pairs_on
        )

    def _pairs_on(self, device: torch.device) -> PairIndex | None:
        """The agent-pair index (this transform's buffers) on `device` (`None` with sparse
        pairs); the transform is moved there first if it is elsewhere."""
        if self._device_probe.device != device:
            self.to(device)
        if not self._pair_names:
            return None
        tensors = {k: getattr(self, f"_pairs_{k}") for k in self._pair_names}
        return PairIndex.from_tensors(self.n_agents, tensors)

    @property
    def _strategy(self) -> SolveStrategy:
        """The backend's own solve strategy (else constraint generation)."""
        return self._pipeline.strategy

    @property
    def _compiler(self):
        """The pipeline's `CompileCache` (compiled stages, failures)."""
        return self._pipeline.compiler

    def _strategy_for(self, n_problems: int) -> SolveStrategy:
        return self._pipeline.strategy_for(n_problems)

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
            f"pairs={self.pairs!r}, constraints=[{names}], action_key={self.action_key!r})"
        )
