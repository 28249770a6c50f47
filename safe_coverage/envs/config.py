"""The validated configuration of the coverage task and its scenario presets.

Every radius, gain and size of the paper's model (Section III, V-A) is a field of
`CoverageConfig`, with the paper's symbol in its docstring. Scenario presets
(`"a"`, `"b"`, `"c"`, `"d"`, `"lab"`) are `CoverageConfig` instances;
`make_config` builds one and applies overrides, rejecting unknown fields.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from .._warnings import warn_at_caller

__all__ = ["CoverageConfig", "SCENARIOS", "make_config", "scenario_names", "ConfigError",
           "MIN_SPAWN_MARGIN", "FLOAT32_MAX_AREA", "check_precision"]

MIN_SPAWN_MARGIN = 0.01
"""The smallest accepted `spawn_margin` [m]: ten times the shield's default
`safety_margin` (1e-3 m), so the start state clears every barrier of `CBFShield.for_env`
after the env's float rounding (a start state inside the shield's margins is unsafe for
the shield, which then executes the stop action forever)."""

FLOAT32_MAX_AREA = 128.0
r"""The largest `area_size` [m] a float32 `CoverageEnv` accepts: below 128 m the float32
spacing of a coordinate is at most $2^{-17} \approx 7.6 \cdot 10^{-6}$ m, under 1 % of
the shield's default `safety_margin` (1e-3 m). Further out the env's rounding of the
next state eats the margin the shield certified in float64 (at 1e3 m the spacing is
6.1e-5 m, at 1e5 m 7.8e-3 m) and the guarantee is lost; a float64 env has no such
limit in practice (spacing 1.5e-11 m at 1e5 m)."""


def check_precision(cfg: CoverageConfig, dtype: Any) -> None:
    """Refuse a state dtype whose rounding the shield's margins cannot absorb.

    Raises:
        ConfigError: a float32 state with `area_size > FLOAT32_MAX_AREA` (names the field).
    """
    import torch

    if dtype == torch.float32 and cfg.area_size > FLOAT32_MAX_AREA:
        spacing = 2.0 ** (math.floor(math.log2(cfg.area_size)) - 23)  # float32 spacing at area_size
        raise ConfigError(
            f"CoverageConfig.area_size={cfg.area_size!r} with dtype=torch.float32: float32 "
            f"coordinates there are {spacing:.2g} m apart, too coarse for the shield's 1e-3 m "
            f"safety margin; use dtype=torch.float64 or area_size <= {FLOAT32_MAX_AREA:g}"
        )


class ConfigError(ValueError):
    """An invalid configuration value; the message names the field."""


@dataclass(frozen=True)
class CoverageConfig:
    """Configuration of `CoverageEnv` (units: m, s).

    Defaults are the paper's scenario (a) with the open choices of `docs/coverage.md`.
    """

    # --- team, task, area --------------------------------------------------------
    n_agents: int = 4
    """N, number of UAVs."""
    n_pois: int = 20
    """M, number of points of interest."""
    n_obstacles: int = 0
    """K (the paper's L), number of static point obstacles."""
    area_size: float = 20.0
    """Side of the square task area W = [0, area_size]^2 [m]."""
    max_steps: int = 80
    """T, the episode horizon [steps]; the episode truncates after it."""
    dt: float = 0.5
    """Delta t, the control period [s] (the paper leaves it open)."""

    # --- UAV model ---------------------------------------------------------------
    uav_radius: float = 0.2
    """R_m, physical radius of a UAV [m]; UAVs collide below 2 R_m."""
    sensing_radius: float = 2.5
    """R_s, sensing radius [m] (also the range in which obstacles are observed)."""
    comm_radius: float = 6.0
    """R_c, communication radius [m]."""
    near_radius: float = 3.0
    """R_eps, near-neighbour radius of the critical-robot definition [m] (0 < R_eps < R_c)."""
    obstacle_safe_distance: float = 0.5
    """R_o, safe distance between a UAV centre and an obstacle centre [m]."""
    v_max: float = 1.0
    """Speed bound ||v_i|| <= v_max [m/s]."""
    u_max: float = 2.0
    """Acceleration bound ||u_i|| <= u_max [m/s^2]; must be >= v_max / dt."""

    # --- sensing and coverage (eq. 5-7) ------------------------------------------
    peak_sensing: float = 2.0
    """S_c, peak sensing capability of eq. (5)."""
    coverage_target: float = 4.0
    """C*, desired effective coverage of every PoI."""
    connectivity_threshold: float = 0.1
    """epsilon, desired algebraic connectivity (reward threshold epsilon + buffer)."""
    laplacian_weights: Literal["binary", "linear"] = "binary"
    """Edge weights a_ij of the Laplacian: `binary` (1 within R_c) or `linear` (1 - d/R_c)."""

    # --- rewards (eq. 24-25) -------------------------------------------------------
    reward_complete: float = 1500.0
    """R^a, team reward when every PoI is covered."""
    reward_poi: float = 75.0
    """R^s, staged reward per newly covered PoI."""
    reward_distance: float = 1.0
    """R^d, factor of the distance penalty to uncovered PoIs."""
    reward_distance_form: Literal["penalty", "potential"] = "penalty"
    """The distance term of eq. (25): `penalty`, the paper's `-R^d sum_j d_j(t_k)` every
    step; `potential`, potential-based shaping `gamma Phi(s') - Phi(s)` with
    `Phi = -R^d sum_j d_j` (Ng, Harada and Russell, 1999; `Phi = 0` once every PoI is
    covered), which leaves the optimal policies unchanged."""
    reward_shaping_gamma: float = 0.97
    """gamma of the potential-based shaping (set it to the learner's discount)."""
    penalty_connectivity: float = 50.0
    """R^c, penalty when lambda_2 (on xi) < epsilon + connectivity_buffer."""
    penalty_collision: float = 30.0
    """R^o, penalty per UAV pair / obstacle closer than the collision distance + buffer."""
    connectivity_buffer: float = 0.1
    """eta of R^con, buffer on lambda_2 (the paper gives no value)."""
    connectivity_radius_buffer: float = 0.0
    """delta of R^con [m]: lambda_2 is taken on the graph with radius `R_c - delta`, so
    the penalty fires inside the safe set, while the team still is connected at `R_c`
    (with binary weights and `eps + eta` below every connected graph's lambda_2: while
    a link of the team's minimum spanning tree is longer than `R_c - delta`); 0 is the
    graph of the shield's constraint (docs/coverage.md, "The connectivity reward")."""
    collision_buffer: float = 0.2
    """psi of R^col, buffer distance [m] (the paper gives no value)."""

    # --- initial state and layout -------------------------------------------------------
    spawn_center: tuple[float, float] | None = None
    """Centre of the square the UAVs start in; `None` means the centre of the area."""
    spawn_size: float = 3.0
    """Side of the start square [m]; spawn_size * sqrt(2) < R_c keeps the team connected."""
    spawn_margin: float = 0.2
    """Extra clearance of the initial state beyond 2 R_m (UAVs) and R_o (obstacles), and
    below R_c (the start square's diagonal) [m]; at least `MIN_SPAWN_MARGIN`."""
    spawn_region: Literal["fixed", "random"] = "fixed"
    """Where the start square lies: `fixed` at `spawn_center`, or `random`: its centre
    drawn per episode and env, uniformly where every UAV stays inside the area (and, with
    fixed `obstacle_positions`, clear of the obstacles); training on randomised spawns."""
    poi_layout: Literal["uniform", "clustered", "scattered", "boundary", "mixed"] = "uniform"
    """How PoIs are drawn: uniform (paper), clustered / scattered (Fig. 9), boundary, or
    mixed: one of those four per episode and env (training on randomised layouts)."""
    poi_margin: float = 0.0
    """PoIs are drawn at least this far from the area border [m]."""
    obstacle_positions: tuple[tuple[float, float], ...] | None = None
    """Fixed obstacle centres; `None` draws n_obstacles at random each episode."""

    # --- observation and actions ------------------------------------------------------
    normalize_observations: bool = True
    """Scale positions by area_size, velocities by v_max, remaining coverage by C*."""
    observation_frame: Literal["absolute", "relative"] = "absolute"
    """`absolute` positions (the paper), or `relative`: obstacles, other UAVs and PoIs
    as offsets from the observing UAV (its own position stays absolute)."""
    poi_order: Literal["index", "nearest"] = "index"
    """PoI slots in the observation: fixed `index` order (the paper), or per observer
    `nearest` first with uncovered PoIs before covered ones."""
    observe_agent_id: bool = False
    """Append the UAV's one-hot index (N dims) to its observation, so that actors with
    shared parameters can take different roles (not in the paper; off by default)."""
    action_type: Literal["continuous", "discrete"] = "continuous"
    """`continuous` accelerations, or `discrete` (zero + n_action_directions) for IQL."""
    n_action_directions: int = 8
    """Number of acceleration directions of the discrete variant (plus the zero action)."""
    discrete_action_magnitude: float | None = None
    """Acceleration of a discrete action [m/s^2]; `None` means v_max / dt."""

    def __post_init__(self) -> None:
        self._validate()

    # ----------------------------------------------------------------------------------
    def _validate(self) -> None:
        def fail(name: str, msg: str) -> None:
            raise ConfigError(f"CoverageConfig.{name}={getattr(self, name)!r}: {msg}")

        for name in ("n_agents", "n_pois", "max_steps", "n_action_directions"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                fail(name, "must be a positive integer")
        if self.n_agents < 2:
            fail("n_agents", "needs at least 2 UAVs (a team)")
        if not isinstance(self.n_obstacles, int) or self.n_obstacles < 0:
            fail("n_obstacles", "must be a non-negative integer")
        for name in (
            "area_size", "dt", "uav_radius", "sensing_radius", "comm_radius", "near_radius",
            "obstacle_safe_distance", "v_max", "u_max", "peak_sensing", "coverage_target",
            "spawn_size",
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                fail(name, "must be a positive finite number")
        for name in (
            "connectivity_threshold", "reward_complete", "reward_poi", "reward_distance",
            "penalty_connectivity", "penalty_collision", "connectivity_buffer",
            "connectivity_radius_buffer", "collision_buffer", "spawn_margin", "poi_margin",
        ):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                fail(name, "must be a non-negative finite number")
        if self.reward_distance_form not in ("penalty", "potential"):
            fail("reward_distance_form", "accepted values: 'penalty', 'potential'")
        g = self.reward_shaping_gamma
        if isinstance(g, bool) or not isinstance(g, (int, float)) or not 0 < g <= 1:
            fail("reward_shaping_gamma", "must be in (0, 1]")
        if self.near_radius >= self.comm_radius:
            fail("near_radius", f"R_eps must be < comm_radius R_c = {self.comm_radius}")
        if 2 * self.uav_radius >= self.comm_radius:
            fail("uav_radius", "2 R_m must be smaller than comm_radius")
        if self.connectivity_radius_buffer >= self.comm_radius:
            fail("connectivity_radius_buffer",
                 f"must be < comm_radius R_c = {self.comm_radius} (R^con's graph radius is "
                 "R_c - connectivity_radius_buffer)")
        if self.u_max < self.v_max / self.dt - 1e-12:
            fail(
                "u_max",
                f"must be >= v_max / dt = {self.v_max / self.dt:g} so that the stop action "
                "u = -v/dt is always admissible",
            )
        if self.laplacian_weights not in ("binary", "linear"):
            fail("laplacian_weights", "accepted values: 'binary', 'linear'")
        if self.poi_layout not in ("uniform", "clustered", "scattered", "boundary", "mixed"):
            fail("poi_layout",
                 "accepted values: 'uniform', 'clustered', 'scattered', 'boundary', 'mixed'")
        if self.spawn_region not in ("fixed", "random"):
            fail("spawn_region", "accepted values: 'fixed', 'random'")
        if self.spawn_region == "random":
            if self.spawn_center is not None:
                fail("spawn_center", "must be None with spawn_region='random' (the centre is "
                                     "drawn per episode)")
            if self.spawn_size + 2 * self.uav_radius > self.area_size:
                fail("spawn_size", f"spawn_size + 2 R_m must be <= area_size = {self.area_size} "
                                   "for a random start square")
        if self.observation_frame not in ("absolute", "relative"):
            fail("observation_frame", "accepted values: 'absolute', 'relative'")
        if self.poi_order not in ("index", "nearest"):
            fail("poi_order", "accepted values: 'index', 'nearest'")
        if not isinstance(self.observe_agent_id, bool):
            fail("observe_agent_id", "must be a bool (true / false)")
        if self.action_type not in ("continuous", "discrete"):
            fail("action_type", "accepted values: 'continuous', 'discrete'")
        if self.discrete_action_magnitude is not None and not (
            0 < self.discrete_action_magnitude <= self.u_max
        ):
            fail("discrete_action_magnitude", f"must be in (0, u_max = {self.u_max}] or None")
        if 2 * self.poi_margin >= self.area_size:
            fail("poi_margin", "must be smaller than area_size / 2")
        if self.spawn_margin < MIN_SPAWN_MARGIN:
            fail(
                "spawn_margin",
                f"must be >= {MIN_SPAWN_MARGIN} m so the start state clears the shield's "
                "safety margin (1e-3 m by default) after float rounding",
            )
        if self.spawn_size * math.sqrt(2) + self.spawn_margin >= self.comm_radius:
            fail(
                "spawn_size",
                f"spawn_size * sqrt(2) + spawn_margin must be < comm_radius = {self.comm_radius} "
                "so the initial team is connected with the margin",
            )
        if self.spawn_size > self.area_size:
            fail("spawn_size", f"must be <= area_size = {self.area_size}")
        if self.spawn_center is not None:
            if len(self.spawn_center) != 2:
                fail("spawn_center", "must be None or a pair (x, y)")
            half = self.spawn_size / 2
            for c in self.spawn_center:
                if not (half <= c <= self.area_size - half):
                    fail("spawn_center", f"the start square must lie inside [0, {self.area_size}]^2")
        if self.n_agents > self.spawn_capacity:
            fail(
                "n_agents",
                f"too many UAVs to place: a start square of side {self.spawn_size} holds at most "
                f"{self.spawn_capacity} UAVs at spacing 2 R_m + spawn_margin = {self.spawn_spacing:g}; "
                "increase spawn_size or reduce n_agents",
            )
        if self.obstacle_positions is not None:
            if len(self.obstacle_positions) != self.n_obstacles:
                fail("obstacle_positions", f"must hold n_obstacles = {self.n_obstacles} pairs")
            for p in self.obstacle_positions:
                if len(p) != 2:
                    fail("obstacle_positions", "every entry must be a pair (x, y)")
                if not all(isinstance(c, (int, float)) and 0 <= c <= self.area_size for c in p):
                    fail("obstacle_positions",
                         f"every centre must be finite and inside the area [0, {self.area_size}]^2")
        if self.v_max > (self.comm_radius - self.near_radius) / (6 * self.dt) + 1e-12:
            warn_at_caller(
                f"CoverageConfig.v_max={self.v_max} breaks Lemma 2's bound "
                f"v_max <= (R_c - R_eps) / (6 dt) = {(self.comm_radius - self.near_radius) / (6 * self.dt):g}: "
                "the critical-edge connectivity barrier no longer implies connectivity"
            )

    # --- derived quantities ---------------------------------------------------------------
    @property
    def spawn_spacing(self) -> float:
        """Minimum centre distance of two UAVs in the initial state [m]."""
        return 2 * self.uav_radius + self.spawn_margin

    @property
    def spawn_capacity(self) -> int:
        """How many UAVs a square grid at `spawn_spacing` fits in the start square."""
        per_side = int(math.floor(self.spawn_size / self.spawn_spacing + 1e-9)) + 1
        return per_side * per_side

    @property
    def action_magnitude(self) -> float:
        """Acceleration of one discrete action [m/s^2]."""
        if self.discrete_action_magnitude is not None:
            return float(self.discrete_action_magnitude)
        return self.v_max / self.dt

    @property
    def n_discrete_actions(self) -> int:
        return self.n_action_directions + 1

    @property
    def obs_core_dim(self) -> int:
        """4N + 3M + 2K, the paper's observation size (Section V-C)."""
        return 4 * self.n_agents + 3 * self.n_pois + 2 * self.n_obstacles

    @property
    def obs_dim(self) -> int:
        """Core dims plus one visibility flag per other agent and per obstacle."""
        return self.obs_core_dim + (self.n_agents - 1) + self.n_obstacles

    def replace(self, **overrides: Any) -> CoverageConfig:
        """A copy with `overrides` applied (unknown fields fail, see `make_config`)."""
        _check_fields(overrides)
        return dataclasses.replace(self, **overrides)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _check_fields(overrides: dict[str, Any]) -> None:
    valid = {f.name for f in dataclasses.fields(CoverageConfig)}
    unknown = sorted(set(overrides) - valid)
    if unknown:
        raise ConfigError(
            f"unknown CoverageConfig field(s) {unknown}; valid fields: {sorted(valid)}"
        )


def _lab() -> CoverageConfig:
    # The physical experiment: 4 UAVs, 10 PoIs, a 4 m x 4 m room (Section V-D). Lengths
    # scale by 4/20 = 0.2 except the UAV radius (real quadrotors, R_m = 0.1 m); speeds
    # scale so that the UAVs still cross the area in about the same number of steps.
    s = 0.2
    return CoverageConfig(
        n_agents=4, n_pois=10, area_size=4.0, uav_radius=0.1, sensing_radius=2.5 * s,
        comm_radius=6.0 * s, near_radius=3.0 * s, obstacle_safe_distance=0.5 * s,
        v_max=1.0 * s, u_max=2.0 * s, spawn_size=0.6, spawn_margin=0.05,
        collision_buffer=0.2 * s, reward_distance=1.0 / s,
    )


SCENARIOS: dict[str, CoverageConfig] = {
    "a": CoverageConfig(),
    "b": CoverageConfig(n_pois=32),
    "c": CoverageConfig(n_obstacles=5),
    "d": CoverageConfig(n_agents=3),
    "lab": _lab(),
}
"""Scenario presets of Section V: (a) 20 PoIs, (b) 32 PoIs, (c) obstacles, (d) 3 UAVs, lab."""


def scenario_names() -> list[str]:
    return list(SCENARIOS)


def make_config(scenario: str | CoverageConfig = "a", **overrides: Any) -> CoverageConfig:
    """The preset `scenario` (or a given config) with `overrides` applied.

    Raises:
        ConfigError: for an unknown scenario, an unknown field, or an invalid value.
    """
    if isinstance(scenario, CoverageConfig):
        base = scenario
    else:
        if scenario not in SCENARIOS:
            raise ConfigError(f"unknown scenario {scenario!r}; available: {scenario_names()}")
        base = SCENARIOS[scenario]
    if not overrides:
        return base
    return base.replace(**overrides)

