"""The validated configuration of the coverage task and its scenario presets.

Every radius, gain and size of the paper's model (Section III, V-A) is a field of
`CoverageConfig`, with the paper's symbol in its docstring. Scenario presets
(`"a"`, `"b"`, `"c"`, `"d"`, `"lab"`, and the swarm family `"swarm16"` ... `"swarm1024"`)
are `CoverageConfig` instances; `make_config` builds one and applies overrides, rejecting
unknown fields.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

from .._warnings import warn_at_caller

__all__ = ["CoverageConfig", "SCENARIOS", "SWARM_SCENARIOS", "SPAWN_LAYOUTS", "make_config",
           "scenario_names", "swarm_scenario_names", "swarm_config", "ConfigError",
           "MIN_SPAWN_MARGIN", "FLOAT32_MAX_AREA", "LAMBDA2_MAX_AGENTS", "check_precision", "default_dtype"]

SPAWN_LAYOUTS = ("square", "lattice", "random_connected")
"""The accepted `CoverageConfig.spawn_layout` values."""

MIN_SPAWN_MARGIN = 0.01
"""The smallest accepted `spawn_margin` [m]: ten times the shield's default
`safety_margin` (1e-3 m), so the start state clears every barrier of `CBFShield.for_env`
after the env's float rounding (a start state inside the shield's margins is unsafe for
the shield, which then executes the stop action forever)."""

LAMBDA2_MAX_AGENTS = 64
"""`CoverageConfig.lambda2="auto"` computes the `lambda2` key up to this many UAVs."""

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
            f"safety margin; use dtype=torch.float64 (or state_dtype='float64') or area_size <= "
            f"{FLOAT32_MAX_AREA:g}"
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
    lambda2: Literal["auto", "exact", "none"] = "auto"
    """The `lambda2` output key: `exact`, the Laplacian's second eigenvalue every step (an
    `O(N^3)` eigen-solve); `none`, no `lambda2` key (`connected` stays exact, and R^con needs
    no eigenvalues when its threshold is below every connected graph's); `auto`: `exact` up
    to `LAMBDA2_MAX_AGENTS` (64) UAVs, `none` above."""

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
    spawn_layout: Literal["square", "lattice", "random_connected"] = "square"
    """How the UAVs start: `square`, uniformly in a square of side `spawn_size` whose
    diagonal is below R_c (a complete graph; the paper's scenarios, at most about 49
    UAVs); `lattice`, a jittered grid of step `lattice_spacing` (connected through its
    grid links, any team size); `random_connected`, grown one UAV at a time within
    `growth_radius` of an already placed one (a random connected graph)."""
    spawn_center: tuple[float, float] | None = None
    """Centre of the start layout (the square, the lattice, the root UAV of
    `random_connected`); `None` means the centre of the area."""
    spawn_size: float = 3.0
    """Side of the start square [m] (`spawn_layout="square"`); spawn_size * sqrt(2) < R_c
    keeps the team connected."""
    lattice_spacing: float | None = None
    """Grid step of `spawn_layout="lattice"` [m]; `None` means R_c / 3. The longest grid
    link with the jitter, plus `spawn_margin`, must stay below R_c, the shortest distance
    (`lattice_spacing - 2 lattice_jitter`) at least `2 R_m + spawn_margin`."""
    lattice_jitter: float | None = None
    """Each lattice coordinate moves uniformly in `[-lattice_jitter, lattice_jitter]` [m];
    `None` means `lattice_spacing / 10`; 0 is the exact grid."""
    growth_radius: float | None = None
    """`spawn_layout="random_connected"`: every UAV starts at most this far from the one
    it grows from [m] (and at least `2 R_m + spawn_margin` from all others); `None` means
    R_c / 2; `growth_radius + spawn_margin` must stay below R_c."""
    spawn_margin: float = 0.2
    """Extra clearance of the initial state beyond 2 R_m (UAVs) and R_o (obstacles), and
    below R_c (the start square's diagonal) [m]; at least `MIN_SPAWN_MARGIN`."""
    spawn_region: Literal["fixed", "random"] = "fixed"
    """Where the start layout lies: `fixed` at `spawn_center`, or `random`: its centre
    drawn per episode and env, uniformly where every UAV stays inside the area (and, with
    fixed `obstacle_positions`, clear of the obstacles); training on randomised spawns."""
    poi_layout: Literal["uniform", "clustered", "scattered", "boundary", "mixed"] = "uniform"
    """How PoIs are drawn: uniform (paper), clustered / scattered (Fig. 9), boundary, or
    mixed: one of those four per episode and env (training on randomised layouts)."""
    poi_margin: float = 0.0
    """PoIs are drawn at least this far from the area border [m]."""
    obstacle_positions: tuple[tuple[float, float], ...] | None = None
    """Fixed obstacle centres; `None` draws n_obstacles at random each episode."""

    state_dtype: Literal["float32", "float64"] = "float32"
    """The dtype of the env's state when `CoverageEnv` is given none (an explicit `dtype`
    wins); float32 is refused for `area_size > FLOAT32_MAX_AREA`, so the swarm scenarios
    wider than that (`swarm256`, `swarm1024`) set float64."""

    # --- observation and actions ------------------------------------------------------
    observation: Literal["full", "local"] = "full"
    """`full`, the paper's observation (4N + 3M + 2K core dims, grows with the team), or
    `local`: every UAV sees its `local_neighbours` nearest UAVs within R_c, its
    `local_pois` nearest uncovered PoIs and its `local_obstacles` nearest obstacles within
    R_s, as offsets from itself, padded and masked (a size independent of N, M and K;
    `observation_frame` and `poi_order` do not apply to it)."""
    local_neighbours: int = 8
    """k of the `local` observation: UAV slots (nearest first, within R_c)."""
    local_pois: int = 8
    """PoI slots of the `local` observation (nearest uncovered first)."""
    local_obstacles: int = 4
    """Obstacle slots of the `local` observation (nearest first, within R_s)."""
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
        if self.lambda2 not in ("auto", "exact", "none"):
            fail("lambda2", "accepted values: 'auto', 'exact', 'none'")
        if self.poi_layout not in ("uniform", "clustered", "scattered", "boundary", "mixed"):
            fail("poi_layout",
                 "accepted values: 'uniform', 'clustered', 'scattered', 'boundary', 'mixed'")
        if self.spawn_region not in ("fixed", "random"):
            fail("spawn_region", "accepted values: 'fixed', 'random'")
        if self.spawn_layout not in SPAWN_LAYOUTS:
            fail("spawn_layout", f"accepted values: {', '.join(map(repr, SPAWN_LAYOUTS))}")
        if self.spawn_region == "random":
            if self.spawn_center is not None:
                fail("spawn_center", "must be None with spawn_region='random' (the centre is "
                                     "drawn per episode)")
            if self.spawn_layout == "square" and self.spawn_size + 2 * self.uav_radius > self.area_size:
                fail("spawn_size", f"spawn_size + 2 R_m must be <= area_size = {self.area_size} "
                                   "for a random start square")
        if self.state_dtype not in ("float32", "float64"):
            fail("state_dtype", "accepted values: 'float32', 'float64'")
        if self.observation not in ("full", "local"):
            fail("observation", "accepted values: 'full', 'local'")
        for name in ("local_neighbours", "local_pois", "local_obstacles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (0 if name == "local_obstacles" else 1):
                fail(name, "must be a positive integer" if name != "local_obstacles"
                     else "must be a non-negative integer")
        if self.observation == "local" and self.observe_agent_id:
            fail("observe_agent_id", "must be false with observation='local' (a one-hot index "
                                     "grows with the team; the local observation does not)")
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
        if self.spawn_layout == "square":
            self._validate_square(fail)
        elif self.spawn_layout == "lattice":
            self._validate_lattice(fail)
        else:
            self._validate_growth(fail)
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

    def _validate_square(self, fail) -> None:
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
                "increase spawn_size or reduce n_agents, or use spawn_layout='lattice' or "
                "'random_connected' (any team size)",
            )

    def _fits(self, fail, field: str, extent: float, what: str) -> None:
        """The start layout's bounding square (side `extent`) keeps every UAV's disc in the area."""
        if extent + 2 * self.uav_radius > self.area_size:
            fail(field, f"{what} spans {extent:g} m; it needs extent + 2 R_m <= area_size = "
                        f"{self.area_size:g} (a smaller step, fewer UAVs or a larger area)")
        if self.spawn_center is not None:
            if len(self.spawn_center) != 2:
                fail("spawn_center", "must be None or a pair (x, y)")
            lo = extent / 2 + self.uav_radius
            if not all(lo <= c <= self.area_size - lo for c in self.spawn_center):
                fail("spawn_center", f"{what} ({extent:g} m wide) around it must keep every UAV "
                                     f"inside the area: accepted coordinates [{lo:g}, "
                                     f"{self.area_size - lo:g}]")

    def _validate_lattice(self, fail) -> None:
        for name in ("lattice_spacing", "lattice_jitter"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))
                                  or not math.isfinite(v) or v < 0):
                fail(name, "must be None or a non-negative finite number [m]")
        s, j = self.effective_lattice_spacing, self.effective_lattice_jitter
        if s - 2 * j < self.spawn_spacing - 1e-12:
            fail("lattice_spacing",
                 f"the closest two lattice UAVs can come is lattice_spacing - 2 lattice_jitter = "
                 f"{s:g} - 2 * {j:g} = {s - 2 * j:g} m; accepted: at least 2 R_m + spawn_margin = "
                 f"{self.spawn_spacing:g} m")
        if self.spawn_link_bound + self.spawn_margin >= self.comm_radius:
            fail("lattice_spacing",
                 f"the longest grid link with the jitter is hypot(lattice_spacing + 2 jitter, "
                 f"2 jitter) = {self.spawn_link_bound:g} m; accepted: it plus spawn_margin = "
                 f"{self.spawn_margin:g} below comm_radius R_c = {self.comm_radius:g} (the "
                 "lattice is connected through its grid links)")
        self._fits(fail, "lattice_spacing", self.spawn_extent,
                   f"a {self.lattice_shape[0]} x {self.lattice_shape[1]} lattice at step {s:g} m")

    def _validate_growth(self, fail) -> None:
        g = self.growth_radius
        if g is not None and (isinstance(g, bool) or not isinstance(g, (int, float))
                              or not math.isfinite(g)):
            fail("growth_radius", "must be None or a finite number [m]")
        g = self.effective_growth_radius
        if not self.spawn_spacing < g < self.comm_radius - self.spawn_margin:
            fail("growth_radius",
                 f"{g:g} m: accepted: above 2 R_m + spawn_margin = {self.spawn_spacing:g} m (a UAV "
                 f"must fit beside its parent) and below R_c - spawn_margin = "
                 f"{self.comm_radius - self.spawn_margin:g} m (its link stays connected)")
        if self.obstacle_positions is not None and self.n_obstacles:
            fail("obstacle_positions",
                 "fixed obstacles are accepted with spawn_layout 'square' or 'lattice'; "
                 "'random_connected' draws its obstacles clear of the grown team")
        # the fallback (an env whose growth got stuck): the lattice of step
        # min(growth_radius, the step that fits the area), around the root, inside the area
        if self.effective_lattice_spacing < self.spawn_spacing:
            fail("n_agents", f"{self.lattice_shape[0]} x {self.lattice_shape[1]} UAVs at least "
                             f"2 R_m + spawn_margin = {self.spawn_spacing:g} m apart do not fit "
                             f"the area of side {self.area_size:g} m (the start's fallback "
                             "lattice); accepted: fewer UAVs or a larger area_size")
        if self.spawn_center is not None:
            if len(self.spawn_center) != 2:
                fail("spawn_center", "must be None or a pair (x, y)")
            lo = self.uav_radius
            if not all(lo <= c <= self.area_size - lo for c in self.spawn_center):
                fail("spawn_center", f"the root UAV must lie inside the area: accepted "
                                     f"coordinates [{lo:g}, {self.area_size - lo:g}]")
        clear = self.obstacle_safe_distance + self.spawn_margin
        if self.n_obstacles and self.n_agents * math.pi * clear**2 > self.area_size**2 / 2:
            fail("n_agents", f"the discs of radius R_o + spawn_margin = {clear:g} m around "
                             "the UAVs, where no obstacle may start, cover more than half "
                             "the area; accepted: n_agents * pi * (R_o + spawn_margin)^2 <= "
                             "area_size^2 / 2")

    # --- derived quantities ---------------------------------------------------------------
    @property
    def reports_lambda2(self) -> bool:
        """The env computes the `lambda2` key: `lambda2="exact"`, or `"auto"` with at most
        `LAMBDA2_MAX_AGENTS` UAVs."""
        if self.lambda2 == "auto":
            return self.n_agents <= LAMBDA2_MAX_AGENTS
        return self.lambda2 == "exact"

    @property
    def effective_lattice_spacing(self) -> float:
        """The lattice step [m]: `lattice_spacing`, or R_c / 3 (`None`); for
        `random_connected`, its fallback lattice's step: `effective_growth_radius`, or
        less where that lattice would not fit the area."""
        if self.spawn_layout == "random_connected":
            cols, rows = self.lattice_shape
            fit = (self.area_size - 2 * self.uav_radius) / max(max(cols, rows) - 1, 1)
            return min(self.effective_growth_radius, fit)
        if self.lattice_spacing is None:
            return self.comm_radius / 3
        return float(self.lattice_spacing)

    @property
    def effective_lattice_jitter(self) -> float:
        """The lattice jitter [m]: `lattice_jitter`, or a tenth of the step (`None`); 0 for
        the fallback lattice of `random_connected`."""
        if self.spawn_layout == "random_connected":
            return 0.0
        if self.lattice_jitter is None:
            return self.effective_lattice_spacing / 10
        return float(self.lattice_jitter)

    @property
    def effective_growth_radius(self) -> float:
        """`growth_radius`, or R_c / 2 (`None`) [m]."""
        return self.comm_radius / 2 if self.growth_radius is None else float(self.growth_radius)

    @property
    def lattice_shape(self) -> tuple[int, int]:
        """(columns, rows) of the lattice: `ceil(sqrt(N))` columns, filled row by row."""
        cols = math.isqrt(self.n_agents - 1) + 1
        return cols, -(-self.n_agents // cols)

    @property
    def spawn_extent(self) -> float:
        """Side of a square that holds every UAV centre of the start layout [m]: the start
        square or the jittered lattice; for `random_connected`, its fallback lattice's (the
        grown team itself is bounded by the area only)."""
        if self.spawn_layout == "square":
            return float(self.spawn_size)
        cols, rows = self.lattice_shape
        return (max(cols, rows) - 1) * self.effective_lattice_spacing + 2 * self.effective_lattice_jitter

    @property
    def spawn_link_bound(self) -> float:
        """The longest link the start graph's connectedness rests on [m]: the start square's
        diagonal (complete graph), the longest jittered lattice link, or `growth_radius`
        (every UAV's link to the one it grew from); below R_c - spawn_margin."""
        if self.spawn_layout == "square":
            return self.spawn_size * math.sqrt(2)
        if self.spawn_layout == "random_connected":
            return self.effective_growth_radius
        s, j = self.effective_lattice_spacing, self.effective_lattice_jitter
        return math.hypot(s + 2 * j, 2 * j)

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
        """`full`: core dims plus one visibility flag per other agent and per obstacle;
        `local`: `4 + 5 k_a + 4 k_p + 3 k_o`, its whole vector (masks included)."""
        if self.observation == "local":
            return 4 + 5 * self.local_neighbours + 4 * self.local_pois + 3 * self.local_obstacles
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


def swarm_config(n_agents: int) -> CoverageConfig:
    r"""The swarm scenario of `n_agents` UAVs: scenario (a)'s density at any team size.

    $N$ UAVs, $M = 5N$ PoIs (uniform), an area of side $20 \sqrt{N / 4}$ m (so PoIs and
    UAVs per square metre are (a)'s), $K = \mathrm{round}(5 N / 4)$ random obstacles
    (scenario (c)'s 5 per 400 m²), the horizon $T = \mathrm{round}(80 \sqrt{N / 4})$
    grown with the side, a jittered lattice start at the centre
    (`spawn_layout="lattice"`, step R_c / 3) and the `local` observation (its size does
    not grow with N), in float64 where the area is wider than `FLOAT32_MAX_AREA`
    (`state_dtype`). R^con keeps (a)'s meaning, "the team is disconnected": (a)'s
    $\epsilon + \eta = 0.2$ lies below $\lambda_2$ of every connected graph of 4 UAVs
    (the path's 0.59), and here $\epsilon = \eta = \lambda_2(\mathrm{path}_N) / 4$ with
    $\lambda_2(\mathrm{path}_N) = 2 (1 - \cos(\pi / N))$ (which also skips the reward's
    eigenvalues). Every other field is (a)'s.

    Raises:
        ConfigError: `n_agents` is not an integer >= 2.

    Examples:
        >>> cfg = swarm_config(64)
        >>> cfg.n_pois, cfg.area_size, cfg.n_obstacles, cfg.max_steps
        (320, 80.0, 80, 320)
    """
    if isinstance(n_agents, bool) or not isinstance(n_agents, int) or n_agents < 2:
        raise ConfigError(f"swarm_config(n_agents={n_agents!r}): accepted: an integer >= 2")
    base = SCENARIOS["a"]
    scale = math.sqrt(n_agents / base.n_agents)
    # R^con fires when the team is disconnected, as in (a): there eps + eta = 0.2 lies below
    # lambda_2 of every connected 4-UAV graph (the path's 0.59); here below the N-path's
    quarter = 0.5 * (1.0 - math.cos(math.pi / n_agents))  # lambda_2(path_N) / 4
    return base.replace(
        connectivity_threshold=quarter, connectivity_buffer=quarter,
        n_agents=n_agents, n_pois=5 * n_agents, n_obstacles=round(5 * n_agents / 4),
        area_size=base.area_size * scale, max_steps=round(base.max_steps * scale),
        spawn_layout="lattice", observation="local",
        state_dtype="float64" if base.area_size * scale > FLOAT32_MAX_AREA else "float32",
    )


SWARM_SCENARIOS: dict[str, CoverageConfig] = {
    f"swarm{n}": swarm_config(n) for n in (16, 64, 256, 1024)
}
"""The swarm family (`swarm_config`): `swarm16`, `swarm64`, `swarm256`, `swarm1024`;
`make_config` also builds `swarm<N>` for any other N >= 2. Areas above
`FLOAT32_MAX_AREA` (`swarm256`, `swarm1024`) run in float64 by default (`state_dtype`)."""


def scenario_names() -> list[str]:
    """The paper's scenarios (`SCENARIOS`): what Table I, the training presets and the
    shipped policies enumerate. The swarm family is `swarm_scenario_names`."""
    return list(SCENARIOS)


def swarm_scenario_names() -> list[str]:
    """The named swarm scenarios (`SWARM_SCENARIOS`), smallest team first."""
    return list(SWARM_SCENARIOS)


def _preset(name: str) -> CoverageConfig:
    if name in SCENARIOS:
        return SCENARIOS[name]
    if name in SWARM_SCENARIOS:
        return SWARM_SCENARIOS[name]
    digits = name[len("swarm"):] if name.startswith("swarm") else ""
    if digits.isdigit() and digits == str(int(digits)) and int(digits) >= 2:
        return swarm_config(int(digits))
    raise ConfigError(f"unknown scenario {name!r}; available: "
                      f"{scenario_names() + swarm_scenario_names()} or swarm<N> for N >= 2 UAVs")


def default_dtype(cfg: CoverageConfig) -> Any:
    """The env's state dtype when `CoverageEnv` is given none: `cfg.state_dtype` as a
    torch dtype."""
    import torch

    return torch.float64 if cfg.state_dtype == "float64" else torch.float32


def make_config(scenario: str | CoverageConfig = "a", **overrides: Any) -> CoverageConfig:
    """The preset `scenario` (or a given config) with `overrides` applied.

    `scenario` is one of the paper's (`scenario_names`), a swarm preset
    (`swarm_scenario_names`) or `swarm<N>` for any N >= 2 (`swarm_config`).

    Raises:
        ConfigError: for an unknown scenario, an unknown field, or an invalid value.
    """
    if isinstance(scenario, CoverageConfig):
        base = scenario
    else:
        base = _preset(scenario)
    if not overrides:
        return base
    return base.replace(**overrides)

