"""The paper's shield for an env with a coverage-style config (`CBFShield.for_env`).

The transform knows nothing about a task; this preset reads the radii and bounds from
`env.config` (duck-typed: any object with the fields in `CONFIG_FIELDS`) and builds the
paper's barriers:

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

import warnings
from collections.abc import Mapping
from typing import Any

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

__all__ = ["CONFIG_FIELDS", "BARRIER_NAMES", "env_config", "coverage_builders", "shield_for_env"]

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


def env_config(env: Any) -> Any:
    """`env.config`, unwrapping `TransformedEnv`s; checks the fields in `CONFIG_FIELDS`.

    Raises:
        AttributeError: if there is no config, or it lacks a field (both named).
    """
    cfg = getattr(env, "config", None)
    probe = env
    while cfg is None and hasattr(probe, "base_env"):
        probe = probe.base_env
        cfg = getattr(probe, "config", None)
    if cfg is None:
        raise AttributeError(
            f"CBFShield.for_env: {type(env).__name__} has no `config`; it must expose "
            f"the fields {list(CONFIG_FIELDS)} (or build the shield with the constructor)"
        )
    missing = [f for f in CONFIG_FIELDS if not hasattr(cfg, f)]
    if missing:
        raise AttributeError(f"CBFShield.for_env: env.config lacks the field(s) {missing}")
    return cfg


def _rates(eta: float | Mapping[str, float]) -> dict[str, float]:
    if not isinstance(eta, Mapping):
        return dict.fromkeys(BARRIER_NAMES, eta)
    unknown = sorted(set(eta) - set(BARRIER_NAMES))
    if unknown:
        raise ValueError(
            f"CBFShield.for_env(eta=...) unknown builder name(s) {unknown}; accepted: {list(BARRIER_NAMES)}"
        )
    return {n: float(eta.get(n, 0.5)) for n in BARRIER_NAMES}


def coverage_builders(
    cfg: Any,
    *,
    obstacles: bool,
    eta: float | Mapping[str, float] = 0.5,
    boundary: bool = False,
    boundary_margin: float = 0.0,
    sides: int = 8,
    connectivity_edges: str = "critical",
    triangle_rule: bool = True,
    connectivity_linearization: str = "conservative",
    connectivity_chords: int = 1,
    safety_margin: float = 1e-3,
) -> list[ConstraintBuilder]:
    """The paper's builders for a config (the arguments are `CBFShield.for_env`'s).

    `safety_margin` [m] keeps the barriers that far inside the config's limits
    (collision at $2 R_m$ + margin, obstacles at $R_o$ + margin, connectivity at
    $R_c$ - margin with neighbours still counted up to $R_c$).
    """
    etas = _rates(eta)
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
    if obstacles:
        builders.append(
            ObstacleBuilder(
                cfg.obstacle_safe_distance + safety_margin,
                sensing_radius=cfg.sensing_radius,
                eta=etas["obstacle"],
            )
        )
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
    return builders


def _has_key(env: Any, key: Any, cfg: Any) -> bool:
    try:
        spec = env.observation_spec
        return unravel_key(key) in [unravel_key(k) for k in spec.keys(True, True)]
    except Exception:  # an env without specs: trust the config
        return getattr(cfg, "n_obstacles", 0) > 0


def shield_for_env(
    cls: type, env: Any, mode: str, backend: Any, builders: Mapping[str, Any], **options: Any
):
    """`CBFShield.for_env`: the paper's shield of class `cls` for `env`.

    Args:
        cls: the shield class.
        env: an env with a `config` (see `env_config`).
        mode: `"joint"` or `"decentralized"`.
        backend: a backend name or object.
        builders: keyword arguments of `coverage_builders`.
        **options: any other keyword of the shield's constructor.
    """
    cfg = env_config(env)
    obstacle_key = options.pop("obstacle_key", "obstacle_position")
    obstacles = obstacle_key is not None and _has_key(env, obstacle_key, cfg)
    barriers = coverage_builders(cfg, obstacles=obstacles, **builders)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the config already warned about Lemma 2
        shield = cls(
            barriers,
            dynamics=DoubleIntegrator(cfg.dt, cfg.v_max, cfg.u_max),
            n_agents=cfg.n_agents,
            mode=mode,
            backend=backend,
            obstacle_key=obstacle_key if obstacles else None,
            **options,
        )
    device = getattr(env, "device", None)
    return shield if device is None else shield.to(device)
