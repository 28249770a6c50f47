"""`ShieldSpec`: the one vocabulary of the coverage shield's options, and the builders.

A `ShieldSpec` says *what* the shield does -- its mode, its QP backend, the paper's
barriers and their options (`safe_coverage.shield.presets`), the intervention penalty,
a disturbance bound, a time budget -- and is validated when it is made. Where the
shield reads and writes its TensorDict keys (`action_key`, `reward_key`, ...) and its
numerical tolerances (`qp_tightening`, `unsafe_tol`, ...) are the transform's own
keywords and stay out of it.

- `ShieldSpec(...)`, `ShieldSpec.from_options(mapping, where=...)` (a command line's or a
  config file's dict: unknown keys are refused here, with the accepted ones) and
  `spec.replace(...)`.
- `CBFShield.from_spec(env_or_config, spec)` -- the shield for an env or a config.
- `shielded_env(env, spec)` -- `TransformedEnv(env, CBFShield.from_spec(env, spec))`,
  the one place a shielded env is built.

Examples:
    >>> from safe_coverage.envs import CoverageEnv
    >>> spec = ShieldSpec.from_options({"mode": "joint", "connectivity_edges": "mst"}, where="demo")
    >>> env = shielded_env(CoverageEnv(num_envs=2, seed=0), spec)
    >>> env.rollout(2)["next", "agents", "action_safe"].shape
    torch.Size([2, 2, 4, 2])
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from typing import Any

from safe_coverage.shield._checks import check_int, check_positive
from safe_coverage.shield.constraints import (
    BoundaryBuilder,
    CollisionBuilder,
    ConnectivityBuilder,
    ObstacleBuilder,
)
from safe_coverage.shield.constraints.base import check_eta
from safe_coverage.shield.constraints.connectivity import EDGE_RULES, LINEARIZATIONS
from safe_coverage.shield.constraints.neighbours import PAIR_RULES
from safe_coverage.shield.constraints.velocity import check_sides
from safe_coverage.shield.disturbance import Disturbance
from safe_coverage.shield.presets import BARRIER_NAMES
from safe_coverage.shield.transform import MODES, CBFShield

__all__ = ["ShieldSpec", "shielded_env"]

#: The builder whose rate each name of `ShieldSpec.eta` (`presets.BARRIER_NAMES`) sets.
_RATE_OWNERS = dict(
    zip(BARRIER_NAMES, (CollisionBuilder, ConnectivityBuilder, ObstacleBuilder, BoundaryBuilder))
)


def _fail(name: str, value: Any, accepted: str) -> ValueError:
    return ValueError(f"ShieldSpec.{name}={value!r}: {accepted}")


def _rates(eta: Any) -> dict[str, float]:
    """`eta` as one rate per barrier name, each checked by its builder's rule."""
    if isinstance(eta, Mapping):
        unknown = sorted(set(eta) - set(_RATE_OWNERS))
        if unknown:
            raise ValueError(
                f"ShieldSpec.eta={dict(eta)!r}: unknown builder name(s) {unknown}; accepted: "
                f"{list(_RATE_OWNERS)}"
            )
        rates = {n: eta.get(n, 0.5) for n in _RATE_OWNERS}
    else:
        rates = dict.fromkeys(_RATE_OWNERS, eta)
    return {n: check_eta(_RATE_OWNERS[n].__name__, v) for n, v in rates.items()}


@dataclass(frozen=True)
class ShieldSpec:
    """The options of the paper's shield for the coverage env, validated when made.

    Every field is a keyword of `CBFShield.for_env`; `CBFShield.for_env(env, **kw)` and
    `CBFShield.from_spec(env, ShieldSpec(**kw))` build the same shield.

    Attributes:
        mode: `"joint"` (one QP per env over all `2N` inputs) or `"decentralized"`
            (one 2-variable QP per agent).
        backend: a QP backend name (`safe_coverage.shield.backends`; resolved when the
            shield is built) or an object with `.solve(QPProblem) -> QPSolution`.
        backend_settings: keyword arguments of the named backend, or `None`.
        eta: the CBF rate in (0, 1] of every barrier, or `{barrier name: eta}` (names:
            `collision`, `connectivity`, `obstacle`, `boundary`; the others keep 0.5).
        boundary: add the keep-inside-the-area barrier (`BoundaryBuilder`).
        boundary_margin: its wall distance [m], `>= 0`.
        sides: polygon rows of the speed / acceleration discs in the QP, `>= 3`.
        connectivity_edges: `"critical"` (the paper's), `"all"` or `"mst"`.
        triangle_rule: Remark 2's edge selection.
        connectivity_linearization: `"conservative"` (chord fan) or `"tangent"` (the
            paper's).
        connectivity_chords: chords per side of the conservative fan, `>= 1`.
        safety_margin: [m] `>= 0`, how far inside the config's limits the barriers sit.
        intervention_penalty: `>= 0`; the reward gets `- penalty * correction`.
        disturbance: a `Disturbance` the shield is robust to, or `None`.
        time_limit_s: the wall-clock budget [s] of one call's QP stage, or `None`.
        compile: run the shield's pure stages through `torch.compile`.
        pairs: the pair structure (docs/shield.md, "Which pairs the shield keeps"):
            `"auto"` (default: `"dense"` up to `DENSE_MAX_AGENTS` = 64 agents and in joint
            mode, `"exact"` above it in decentralized mode), `"dense"` (every pair, the
            paper's teams), `"exact"` (only pairs whose rows an admissible action can make
            active: the same safe action) or `"one_step"` (only pairs one step can bring
            into contact: safe, the action may change). `"auto"` is the shield's behaviour
            before the option existed for every team the coverage env accepts.

    Raises:
        ValueError: a bad value, naming the field and what it accepts.
        TypeError: `disturbance` that is not a `Disturbance`.

    Examples:
        >>> spec = ShieldSpec(mode="decentralized", eta={"collision": 0.3})
        >>> spec.replace(boundary=True).boundary
        True
        >>> ShieldSpec(connectivity_edges="some")
        Traceback (most recent call last):
        ...
        ValueError: ShieldSpec.connectivity_edges='some': accepted values: ['critical', 'all', 'mst']
    """

    mode: str = "joint"
    backend: str | Any = "torch"
    backend_settings: Mapping[str, Any] | None = None
    eta: float | Mapping[str, float] = 0.5
    boundary: bool = False
    boundary_margin: float = 0.0
    sides: int = 8
    connectivity_edges: str = "critical"
    triangle_rule: bool = True
    connectivity_linearization: str = "conservative"
    connectivity_chords: int = 1
    safety_margin: float = 1e-3
    intervention_penalty: float = 0.0
    disturbance: Disturbance | None = None
    time_limit_s: float | None = None
    compile: bool = False
    pairs: str = "auto"

    def __post_init__(self) -> None:
        for name, accepted in (
            ("mode", MODES),
            ("pairs", PAIR_RULES),
            ("connectivity_edges", EDGE_RULES),
            ("connectivity_linearization", LINEARIZATIONS),
        ):
            if getattr(self, name) not in accepted:
                raise _fail(name, getattr(self, name), f"accepted values: {list(accepted)}")
        if isinstance(self.backend, str):
            if not self.backend:
                raise _fail("backend", self.backend, "a registered backend name")
        elif not callable(getattr(self.backend, "solve", None)):
            raise _fail("backend", self.backend, "a backend name or an object with .solve")
        if self.backend_settings is not None:
            if not isinstance(self.backend_settings, Mapping):
                raise _fail("backend_settings", self.backend_settings, "a mapping or None")
            object.__setattr__(self, "backend_settings", dict(self.backend_settings))
        self.rates()
        if isinstance(self.eta, Mapping):
            object.__setattr__(self, "eta", dict(self.eta))
        for name in ("boundary", "triangle_rule", "compile"):
            if not isinstance(getattr(self, name), bool):
                raise _fail(name, getattr(self, name), "must be True or False")
        check_sides("ShieldSpec", self.sides)
        check_int("ShieldSpec", "connectivity_chords", self.connectivity_chords, minimum=1)
        for name in ("boundary_margin", "safety_margin", "intervention_penalty"):
            check_positive("ShieldSpec", name, getattr(self, name), allow_zero=True)
        if self.disturbance is not None and not isinstance(self.disturbance, Disturbance):
            raise TypeError(
                f"ShieldSpec.disturbance={self.disturbance!r}: must be a Disturbance or None"
            )
        if self.time_limit_s is not None:
            try:
                check_positive("ShieldSpec", "time_limit_s", self.time_limit_s)
            except ValueError as err:
                raise ValueError(f"{err} of seconds, or None (no wall-clock budget)") from None

    # ------------------------------------------------------------------------------
    @classmethod
    def option_names(cls, exclude: Collection[str] = ()) -> list[str]:
        """The fields, sorted, less `exclude` (those a caller sets another way)."""
        return sorted(f.name for f in dataclasses.fields(cls) if f.name not in exclude)

    @classmethod
    def check_keys(
        cls, keys: Collection[str], *, where: str, exclude: Collection[str] = ()
    ) -> None:
        """Refuse keys that are not fields (or are in `exclude`).

        Raises:
            ValueError: `"{where}: unknown key(s) [...]; accepted: [...]"`.
        """
        accepted = cls.option_names(exclude)
        unknown = sorted(set(keys) - set(accepted))
        if unknown:
            raise ValueError(f"{where}: unknown key(s) {unknown}; accepted: {accepted}")

    @classmethod
    def from_options(
        cls,
        options: Mapping[str, Any],
        *,
        where: str,
        exclude: Collection[str] = (),
        base: ShieldSpec | None = None,
    ) -> ShieldSpec:
        """A spec from a mapping of field values (a config file's, a command line's).

        Args:
            options: `{field: value}`.

        Keyword Args:
            where: who passed `options`, for the messages (`"TrainConfig.shield_options"`).
            exclude: fields `options` may not set (the caller sets them itself).
            base: the spec whose other fields are kept (default: the defaults).

        Raises:
            ValueError: an unknown key (`check_keys`, listing the accepted ones), or
                `"{where}={options}: <the field's message>"` for a bad value.
        """
        if not isinstance(options, Mapping):
            raise ValueError(f"{where}={options!r}: must be a mapping of ShieldSpec fields")
        cls.check_keys(options, where=where, exclude=exclude)
        try:
            return dataclasses.replace(base or cls(), **options)
        except (TypeError, ValueError) as err:
            raise ValueError(f"{where}={dict(options)!r}: {err}") from None

    def replace(self, **changes: Any) -> ShieldSpec:
        """A copy with `changes` applied and validated (unknown fields are refused)."""
        return ShieldSpec.from_options(changes, where="ShieldSpec.replace", base=self)

    def rates(self) -> dict[str, float]:
        """`eta` as one rate per barrier name (`presets.BARRIER_NAMES`)."""
        return _rates(self.eta)

    def kwargs(self) -> dict[str, Any]:
        """The `CBFShield.for_env` keywords of this spec (every field)."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}


def shielded_env(env: Any, spec: ShieldSpec, **keys: Any):
    """`TransformedEnv(env, CBFShield.from_spec(env, spec, **keys))`: the coverage env
    behind the paper's shield.

    Args:
        env: an env with a `config` (a `CoverageEnv`, or a `TransformedEnv` of one).
        spec: the shield's options.
        **keys: the shield's TensorDict keys and numerical tolerances, if not the
            defaults (`CBFShield`'s keywords).

    Raises:
        TypeError: `spec` is not a `ShieldSpec`.
    """
    from torchrl.envs import TransformedEnv

    return TransformedEnv(env, CBFShield.from_spec(env, spec, **keys))
