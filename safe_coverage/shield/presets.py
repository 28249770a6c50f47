"""The paper's shield for an env with a coverage-style config (`CBFShield.for_env`).

The transform knows nothing about a task; this preset reads the radii and bounds from
`env.config` or a config given directly (duck-typed: any object with the fields in
`CONFIG_FIELDS`) and builds the paper's barriers with the options of a `ShieldSpec`:

- collision, eq. (19): $\\|\\xi_i - \\xi_j\\|^2 \\ge (2 R_m)^2$, neighbours within $R_c$;
- connectivity, eq. (18), on the critical edges of Definition 1 with Remark 2's
  triangle rule: $\\|\\xi_i - \\xi_j\\|^2 \\le R_c^2$;
- obstacles within $R_s$, eq. (20): $\\|\\xi_i - o_k\\|^2 \\ge R_o^2$ (if the env has the
  obstacle key);
- the speed limit $\\|v_{k+1}\\| \\le v_{max}$ and the acceleration bound
  $\\|u\\| \\le u_{max}$ (polygons in the QP, exact in the certificate);
- optionally the keep-inside-the-area barrier.
"""

from __future__ import annotations

import math
import warnings
from typing import TYPE_CHECKING, Any

from tensordict.utils import unravel_key

from safe_coverage.shield.constraints import (
    BoundaryBuilder,
    CollisionBuilder,
    ConnectivityBuilder,
    ConstraintBuilder,
    InputBound,
    ObstacleBuilder,
    VelocityLimit,
)
from safe_coverage.shield.dynamics import DoubleIntegrator

if TYPE_CHECKING:
    from safe_coverage.shield.spec import ShieldSpec

__all__ = [
    "CONFIG_FIELDS",
    "BARRIER_NAMES",
    "env_config",
    "coverage_builders",
    "check_start",
    "shield_from_spec",
]

#: What the preset reads from `env.config`.
CONFIG_FIELDS = (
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

#: The builders whose rate `eta` the preset sets by name.
BARRIER_NAMES = ("collision", "connectivity", "obstacle", "boundary")

#: The `ShieldSpec` fields that shape the barriers (`coverage_builders`); the others are
#: keywords of the shield's constructor.
_BUILDER_OPTIONS = (
    "eta",
    "boundary",
    "boundary_margin",
    "sides",
    "connectivity_edges",
    "triangle_rule",
    "connectivity_linearization",
    "connectivity_chords",
    "safety_margin",
)


def env_config(env: Any) -> Any:
    """`env.config`, unwrapping `TransformedEnv`s, or `env` itself where it is a config
    (it has every field in `CONFIG_FIELDS` and no `config`); checks the fields.

    Raises:
        AttributeError: if there is no config, or it lacks a field (both named).
    """
    cfg = getattr(env, "config", None)
    probe = env
    while cfg is None and hasattr(probe, "base_env"):
        probe = probe.base_env
        cfg = getattr(probe, "config", None)
    if cfg is None and all(hasattr(env, f) for f in CONFIG_FIELDS):
        cfg = env
    if cfg is None:
        raise AttributeError(
            f"CBFShield.for_env: {type(env).__name__} has no `config`; it must expose "
            f"the fields {list(CONFIG_FIELDS)} (or pass the config itself, or build the shield with the constructor)"
        )
    missing = [f for f in CONFIG_FIELDS if not hasattr(cfg, f)]
    if missing:
        raise AttributeError(f"CBFShield.for_env: env.config lacks the field(s) {missing}")
    return cfg


def coverage_builders(cfg: Any, spec: ShieldSpec, *, obstacles: bool) -> list[ConstraintBuilder]:
    """The paper's builders for a config, with the options of `spec` (a `ShieldSpec`).

    `spec.safety_margin` [m] keeps the barriers that far inside the config's limits
    (collision at $2 R_m$ + margin, obstacles at $R_o$ + margin, connectivity at
    $R_c$ - margin with neighbours still counted up to $R_c$). With a
    `spec.disturbance` the barriers on $\\xi_k$ also keep the position error
    $\\delta_p$ of the true position $x_{k+1} = \\xi_k + w^x_k$ (pairs $2\\delta_p$,
    obstacles and walls $\\delta_p$); the shield itself adds the robust margins of the
    prediction.

    Raises:
        ValueError: naming `Disturbance.position`, where the env's start state would not
            clear the tightened barriers (`check_start`).
    """
    etas = spec.rates()
    safety_margin = spec.safety_margin
    dp = 0.0 if spec.disturbance is None else spec.disturbance.position
    margin = safety_margin + 2.0 * dp  # pair distances: 2 R_m + margin, R_c - margin
    if dp:
        check_start(cfg, safety_margin, dp)
    builders: list[ConstraintBuilder] = [
        CollisionBuilder(
            cfg.uav_radius + margin / 2,
            neighbour_radius=cfg.comm_radius,
            eta=etas["collision"],
        ),
        ConnectivityBuilder(
            cfg.comm_radius - margin,
            cfg.near_radius,
            neighbour_radius=cfg.comm_radius,
            edges=spec.connectivity_edges,
            triangle_rule=spec.triangle_rule,
            linearization=spec.connectivity_linearization,
            chords=spec.connectivity_chords,
            eta=etas["connectivity"],
        ),
    ]
    if obstacles:
        builders.append(
            ObstacleBuilder(
                cfg.obstacle_safe_distance + safety_margin + dp,
                sensing_radius=cfg.sensing_radius,
                eta=etas["obstacle"],
            )
        )
    builders += [
        VelocityLimit(cfg.v_max, sides=spec.sides),
        InputBound(cfg.u_max, sides=spec.sides),
    ]
    if spec.boundary:
        builders.append(
            BoundaryBuilder(
                (0.0, 0.0),
                (cfg.area_size, cfg.area_size),
                margin=spec.boundary_margin + dp,
                eta=etas["boundary"],
            )
        )
    return builders


def check_start(cfg: Any, safety_margin: float, dp: float) -> None:
    """Refuse a position error the env's start state cannot clear.

    The start grid keeps UAVs `2 R_m + spawn_margin` apart, obstacles `R_o + spawn_margin`
    away and the start square's diagonal `spawn_margin` below `R_c` (`CoverageConfig`);
    the tightened barriers need `safety_margin + 2 dp` between UAVs and below `R_c`.
    Read only where the config has `spawn_margin` and `spawn_size`.

    Raises:
        ValueError: naming `Disturbance.position` and the limit.
    """
    spawn_margin = getattr(cfg, "spawn_margin", None)
    spawn_size = getattr(cfg, "spawn_size", None)
    if spawn_margin is None or spawn_size is None:
        return
    need = safety_margin + 2.0 * dp
    diagonal = spawn_size * math.sqrt(2.0)
    if spawn_margin < need or diagonal + need >= cfg.comm_radius:
        limit = min(spawn_margin - safety_margin, cfg.comm_radius - diagonal - safety_margin) / 2
        raise ValueError(
            f"Disturbance.position={dp!r}: the start state would not clear the tightened "
            f"barriers (UAVs start 2 R_m + spawn_margin = {2 * cfg.uav_radius + spawn_margin:g} m "
            f"apart and the start square's diagonal is {diagonal:g} m, but the barriers need "
            f"safety_margin + 2 * position = {need:g} m of both); accepted: position <= "
            f"{max(limit, 0.0):g} m for this config (or raise CoverageConfig.spawn_margin)"
        )


def _has_key(env: Any, key: Any, cfg: Any) -> bool:
    try:
        spec = env.observation_spec
        return unravel_key(key) in [unravel_key(k) for k in spec.keys(True, True)]
    except Exception:  # an env without specs: trust the config
        return getattr(cfg, "n_obstacles", 0) > 0


def shield_from_spec(cls: type, env: Any, spec: ShieldSpec, **options: Any):
    """`CBFShield.for_env` / `CBFShield.from_spec`: the paper's shield of class `cls`.

    Args:
        cls: the shield class.
        env: an env with a `config`, or the config itself (see `env_config`).
        spec: the shield's options (a `ShieldSpec`).
        **options: the shield's TensorDict keys and tolerances (any other keyword of
            its constructor); `n_agents` sets the team size (default: the config's),
            e.g. one UAV's local team.
    """
    cfg = env_config(env)
    obstacle_key = options.pop("obstacle_key", "obstacle_position")
    n_agents = options.pop("n_agents", None) or cfg.n_agents
    obstacles = obstacle_key is not None and _has_key(env, obstacle_key, cfg)
    barriers = coverage_builders(cfg, spec, obstacles=obstacles)
    shield_options = {k: v for k, v in spec.kwargs().items() if k not in _BUILDER_OPTIONS}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the config already warned about Lemma 2
        shield = cls(
            barriers,
            dynamics=DoubleIntegrator(cfg.dt, cfg.v_max, cfg.u_max),
            n_agents=n_agents,
            obstacle_key=obstacle_key if obstacles else None,
            **shield_options,
            **options,
        )
    device = getattr(env, "device", None)
    return shield if device is None else shield.to(device)
