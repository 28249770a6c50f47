"""The batched multi-UAV dynamic coverage task as a TorchRL `EnvBase`."""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .config import CoverageConfig, check_precision, default_dtype, make_config
from .graph import (
    adjacency,
    algebraic_connectivity,
    is_connected,
    min_connected_lambda2,
    reachability,
    squared_distance,
)
from .layout import (
    obstacle_clearance,
    sample_obstacles,
    sample_pois,
    sample_spawn_centers,
    sample_uavs,
    spawn_center,
)
from .model import (
    clip_norm,
    collision_flags,
    collision_penalty,
    compensated_position,
    connectivity_penalty,
    coverage_error,
    coverage_reward,
    distance_potential,
    double_integrator_step,
    sensing_quality,
)
from .observation import (
    assemble_local_observation,
    build_local_observation,
    build_observation,
    observation_layout,
    others_index,
)
from .sparse import (
    nearest_distance,
    nearest_slots,
    nearest_uncovered,
    points_within,
    sensing_gain,
    slot_components,
    uav_slots,
    use_sparse,
)

__all__ = ["CoverageEnv"]

AGENTS = "agents"


class CoverageEnv(EnvBase):
    """N double-integrator UAVs cover M points of interest (Ma et al., Sections III-IV).

    Each step every UAV applies an acceleration `u_i`; positions and velocities follow
    eq. (4) with `||v_i|| <= v_max`; every PoI accumulates the sensing quality eq. (5)
    of all UAVs (eq. 6); the episode terminates when every PoI has reached `C*`
    (e = 0, eq. 7) and truncates after `max_steps`. Rewards are eq. (24)-(25).

    The env knows nothing about safety filters: it reports the true state and the
    safety flags, and a shield (`CBFShield`) can be put in
    front of it as a transform.

    Args:
        config: a `CoverageConfig`; default: scenario `"a"`.

    Keyword Args:
        scenario: a preset name (`"a"`, `"b"`, `"c"`, `"d"`, `"lab"`, or the swarm
            family's `"swarm16"` ... `"swarm1024"`, `"swarm<N>"`) used when `config` is
            `None`.
        num_envs: batch size `B` of independent episodes.
        device: torch device of every tensor.
        dtype: floating dtype of the state; default: the config's `state_dtype`
            (`torch.float32`; `torch.float64` for `swarm256` and `swarm1024`, whose areas
            are wider than `FLOAT32_MAX_AREA`, where float32 is refused).
        seed: optional seed of the env's generator.
        **overrides: config fields to override (unknown names fail).

    Keys (`B = num_envs`, `N` UAVs, `M` PoIs, `K` obstacles):
        `("agents", "observation") [B, N, obs_dim]`, `("agents", "action") [B, N, 2]`
        (discrete variant: `[B, N]` indices), `("agents", "reward") [B, N, 1]`,
        `("agents", "position"|"velocity") [B, N, 2]`, `obstacle_position [B, K, 2]`,
        `poi_position [B, M, 2]`, `poi_coverage [B, M]`, `lambda2`, `connected`,
        `collision`, `coverage_error`, `step_count` (all `[B, 1]`) and
        `done`/`terminated`/`truncated [B, 1]`. `lambda2` only where
        `config.reports_lambda2` (`lambda2="auto"`: up to 64 UAVs).

    Above `DENSE_MAX_AGENTS` (64) UAVs the step reads radius searches and k-d trees
    instead of the `[N, N]` and `[N, M]` distances (`safe_coverage.envs.sparse`): the
    same flags, rewards and slots, the coverage equal to rounding.

    Examples:
        >>> env = CoverageEnv(scenario="a", num_envs=8, seed=0)
        >>> td = env.rollout(5)
        >>> td["agents", "observation"].shape
        torch.Size([8, 5, 4, 79])
        >>> td["next", "agents", "reward"].shape
        torch.Size([8, 5, 4, 1])
    """

    batch_locked = True

    def __init__(
        self,
        config: CoverageConfig | None = None,
        *,
        scenario: str | None = None,
        num_envs: int = 1,
        device: torch.device | str = "cpu",
        dtype: torch.dtype | None = None,
        seed: int | None = None,
        **overrides: Any,
    ) -> None:
        if config is not None and scenario is not None:
            raise ValueError("pass either config or scenario, not both")
        if config is None:
            config = make_config(scenario or "a", **overrides)
        elif overrides:
            config = config.replace(**overrides)
        if not isinstance(config, CoverageConfig):
            raise TypeError(f"config must be a CoverageConfig, got {type(config).__name__}")
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs={num_envs!r}: must be a positive integer")
        if dtype is None:
            dtype = default_dtype(config)
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype={dtype}: accepted values: torch.float32, torch.float64")
        check_precision(config, dtype)
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = config
        self.dtype = dtype
        self.layout = observation_layout(config)
        self._check_fixed_obstacles()
        others = others_index(config.n_agents, self.device) if config.observation == "full" else None
        self.register_buffer("_others", others, persistent=False)
        n_dir = config.n_action_directions
        ang = torch.arange(n_dir, dtype=torch.float64) * (2 * math.pi / n_dir)
        table = torch.cat([torch.zeros(1, 2, dtype=torch.float64),
                           torch.stack([ang.cos(), ang.sin()], -1) * config.action_magnitude])
        self.register_buffer("action_table", table.to(device=self.device, dtype=dtype), persistent=False)
        self._generator = torch.Generator(device=self.device)
        self._generator.manual_seed(
            int(torch.empty((), dtype=torch.int64).random_().item()) if seed is None else seed
        )
        self._sparse = use_sparse(config.n_agents)
        self._slot_cache: tuple | None = None  # the step's neighbour slots, for its observation
        self._make_specs()
        self._state: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------------ specs
    def _make_specs(self) -> None:
        cfg, dev, dt = self.config, self.device, self.dtype
        N, M, K = cfg.n_agents, cfg.n_pois, cfg.n_obstacles
        if cfg.action_type == "continuous":
            action = Bounded(-cfg.u_max, cfg.u_max, shape=(N, 2), device=dev, dtype=dt)
        else:
            action = Categorical(cfg.n_discrete_actions, shape=(N,), device=dev, dtype=torch.int64)
        self.full_action_spec_unbatched = Composite(
            {AGENTS: Composite(action=action, shape=(N,), device=dev)}, device=dev
        )
        scalar_bool = Categorical(2, shape=(1,), dtype=torch.bool, device=dev)
        local = {}
        if cfg.observation == "local":
            k = self.layout.neighbours
            local = {
                "observation_mask": Categorical(2, shape=(N, self.layout.mask_dim), dtype=torch.bool,
                                                device=dev),
                "neighbour_index": Bounded(-1, N - 1, shape=(N, k), dtype=torch.int64, device=dev),
            }
        self.full_observation_spec_unbatched = Composite(
            {
                AGENTS: Composite(
                    observation=Unbounded(shape=(N, self.layout.dim), device=dev, dtype=dt),
                    position=Unbounded(shape=(N, 2), device=dev, dtype=dt),
                    velocity=Unbounded(shape=(N, 2), device=dev, dtype=dt),
                    **local,
                    shape=(N,),
                    device=dev,
                ),
                "obstacle_position": Unbounded(shape=(K, 2), device=dev, dtype=dt),
                "poi_position": Unbounded(shape=(M, 2), device=dev, dtype=dt),
                "poi_coverage": Unbounded(shape=(M,), device=dev, dtype=dt),
                **({"lambda2": Unbounded(shape=(1,), device=dev, dtype=dt)}
                   if cfg.reports_lambda2 else {}),
                "coverage_error": Unbounded(shape=(1,), device=dev, dtype=dt),
                "connected": scalar_bool.clone(),
                "collision": scalar_bool.clone(),
                "step_count": Unbounded(shape=(1,), device=dev, dtype=torch.int64),
            },
            device=dev,
        )
        self.full_reward_spec_unbatched = Composite(
            {AGENTS: Composite(reward=Unbounded(shape=(N, 1), device=dev, dtype=dt), shape=(N,))},
            device=dev,
        )
        self.full_done_spec_unbatched = Composite(
            done=scalar_bool.clone(), terminated=scalar_bool.clone(), truncated=scalar_bool.clone(),
            device=dev,
        )

    def _check_fixed_obstacles(self) -> None:
        cfg = self.config
        if cfg.obstacle_positions is None:
            return
        cx, cy = spawn_center(cfg)
        what = "start square" if cfg.spawn_layout == "square" else "start lattice's bounding square"
        for p in cfg.obstacle_positions:
            qx = max(abs(p[0] - cx) - cfg.spawn_extent / 2, 0.0)
            qy = max(abs(p[1] - cy) - cfg.spawn_extent / 2, 0.0)
            if math.hypot(qx, qy) < obstacle_clearance(cfg):
                raise ValueError(
                    f"CoverageConfig.obstacle_positions: obstacle {tuple(p)} is closer than "
                    f"R_o + spawn_margin = {obstacle_clearance(cfg):g} to the {what}"
                )

    # ------------------------------------------------------------------ seeding
    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            seed = int(torch.empty((), dtype=torch.int64).random_().item())
        self._generator.manual_seed(int(seed))

    # ------------------------------------------------------------------ reset
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        cfg, B = self.config, self.batch_size[0]
        gen, dev, dt = self._generator, self.device, self.dtype
        center = sample_spawn_centers(cfg, B, gen, dev, dt)
        pos = sample_uavs(cfg, B, gen, dev, dt, center=center)
        obst = sample_obstacles(cfg, B, gen, dev, dt, center=center, uavs=pos)
        poi = sample_pois(cfg, B, gen, dev, dt)
        vel = torch.zeros_like(pos)
        cov = self._sensing_total(pos, poi)  # eq. (6), t0
        fresh = {
            "position": pos, "velocity": vel, "obstacles": obst, "poi": poi, "coverage": cov,
            "step": torch.zeros(B, dtype=torch.int64, device=dev),
        }
        mask = None
        if tensordict is not None and "_reset" in tensordict.keys() and self._state:
            mask = tensordict.get("_reset").reshape(B)
        if mask is None:
            self._state = fresh
        else:
            for k, v in fresh.items():
                m = mask.view(B, *([1] * (v.dim() - 1)))
                self._state[k] = torch.where(m, v, self._state[k])
        s = self._state
        zero_done = torch.zeros(B, 1, dtype=torch.bool, device=dev)
        out = self._observe(s["position"], s["velocity"])
        out.update(done=zero_done, terminated=zero_done.clone(), truncated=zero_done.clone())
        if mask is not None:
            # envs that were not reset keep their done state
            for key in ("done", "terminated", "truncated"):
                prev = tensordict.get(key, None)
                if prev is not None:
                    out[key] = torch.where(mask.view(B, 1), zero_done, prev.reshape(B, 1))
        return TensorDict(out, batch_size=self.batch_size, device=dev)

    # ------------------------------------------------------------------ step
    def _action_to_acceleration(self, action: torch.Tensor) -> torch.Tensor:
        cfg, B = self.config, self.batch_size[0]
        key = "('agents', 'action')"
        if cfg.action_type == "discrete":
            if action.shape != (B, cfg.n_agents) or action.is_floating_point():
                raise ValueError(
                    f"{key}: expected integer indices of shape {(B, cfg.n_agents)} in "
                    f"[0, {cfg.n_discrete_actions}), got {action.dtype} {tuple(action.shape)}"
                )
            if bool(((action < 0) | (action >= cfg.n_discrete_actions)).any()):
                raise ValueError(f"{key}: indices must lie in [0, {cfg.n_discrete_actions})")
            return self.action_table[action]
        if action.shape != (B, cfg.n_agents, 2):
            raise ValueError(
                f"{key}: expected shape {(B, cfg.n_agents, 2)} (accelerations in m/s^2), "
                f"got {tuple(action.shape)}"
            )
        if not bool(torch.isfinite(action).all()):
            raise ValueError(f"{key}: contains NaN or inf; the env never integrates them")
        return clip_norm(action.to(self.dtype), cfg.u_max)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = self._action_to_acceleration(tensordict.get((AGENTS, "action")))
        pos, vel = self._integrate(self._state["position"], self._state["velocity"], u)
        self._state, out = self._transition(self._state, pos, vel)
        return TensorDict(out, batch_size=self.batch_size, device=self.device)

    def _transition(self, s: dict, pos: torch.Tensor, vel: torch.Tensor) -> tuple[dict, dict]:
        """The step from state `s` to the moved UAVs `pos, vel`: coverage eq. (6),
        rewards eq. (24)-(25), episode end. Pure: returns the new state and the step's
        output (observation, reward, done flags) and changes nothing."""
        cfg = self.config
        if self._sparse:
            return self._transition_sparse(s, pos, vel)
        poi, obst = s["poi"], s["obstacles"]
        d2_poi = squared_distance(pos, poi)  # [B,N,M]
        covered_before = s["coverage"] >= cfg.coverage_target
        phi_before = None
        if cfg.reward_distance_form == "potential":
            phi_before = distance_potential(cfg, squared_distance(s["position"], poi),
                                            covered_before)
        gain = sensing_quality(pos, poi, cfg.peak_sensing, cfg.sensing_radius, sqdist=d2_poi)
        cov = s["coverage"] + gain.sum(-2)  # eq. (6)
        covered = cov >= cfg.coverage_target
        newly = (covered & ~covered_before).sum(-1)
        new = dict(s, position=pos, velocity=vel, coverage=cov, step=s["step"] + 1)

        xi = compensated_position(pos, vel, cfg.dt)
        d2_xi = squared_distance(xi)
        r_cov = coverage_reward(cfg, d2_poi, covered, newly, phi_before)  # [B]
        r_con, _ = connectivity_penalty(cfg, xi, sqdist=d2_xi)  # [B]
        r_col = collision_penalty(cfg, d2_xi, squared_distance(xi, obst))  # [B,N]
        return new, self._finish(new, covered, pos, vel, r_cov, r_con, r_col, d2_poi)

    def _finish(self, new: dict, covered: torch.Tensor, pos: torch.Tensor, vel: torch.Tensor,
                r_cov: torch.Tensor, r_con: torch.Tensor, r_col: torch.Tensor,
                d2_poi: torch.Tensor | None) -> dict:
        """The step's output from its reward terms: eq. (24), the done flags, the observation."""
        cfg = self.config
        reward = (r_cov + r_con).unsqueeze(-1) + r_col  # [B,N]

        terminated = covered.all(-1, keepdim=True)
        truncated = (new["step"] >= cfg.max_steps).unsqueeze(-1) & ~terminated
        out = self._observe(pos, vel, new, poi_sqdist=d2_poi)
        out[AGENTS].set("reward", reward.unsqueeze(-1))
        out.update(done=terminated | truncated, terminated=terminated, truncated=truncated)
        return out

    # ------------------------------------------------------------------ large teams
    def _sensing_total(self, pos: torch.Tensor, poi: torch.Tensor) -> torch.Tensor:
        """`sum_i P(x_i, p_j)`, eq. (5)-(6), `[B, M]`: dense up to 64 UAVs, else over the
        UAVs within R_s of each PoI (`sparse.sensing_gain`, equal to rounding)."""
        cfg = self.config
        if self._sparse:
            return sensing_gain(pos, poi, cfg.peak_sensing, cfg.sensing_radius)
        return sensing_quality(pos, poi, cfg.peak_sensing, cfg.sensing_radius).sum(-2)

    def _transition_sparse(self, s: dict, pos: torch.Tensor, vel: torch.Tensor) -> tuple[dict, dict]:
        """`_transition` above 64 UAVs: the same terms from radius searches and k-d trees."""
        cfg = self.config
        poi, obst = s["poi"], s["obstacles"]
        covered_before = s["coverage"] >= cfg.coverage_target
        phi_before = None
        if cfg.reward_distance_form == "potential":
            phi_before = distance_potential(cfg, None, covered_before,
                                            nearest_distance(poi, s["position"]))
        cov = s["coverage"] + self._sensing_total(pos, poi)  # eq. (6)
        covered = cov >= cfg.coverage_target
        newly = (covered & ~covered_before).sum(-1)
        new = dict(s, position=pos, velocity=vel, coverage=cov, step=s["step"] + 1)
        r_cov = coverage_reward(cfg, None, covered, newly, phi_before,
                                nearest=nearest_distance(poi, pos))  # [B]

        xi = compensated_position(pos, vel, cfg.dt)
        con_radius = cfg.comm_radius - cfg.connectivity_radius_buffer
        col_radius = 2 * cfg.uav_radius + cfg.collision_buffer
        ob_radius = cfg.obstacle_safe_distance + cfg.collision_buffer
        # one search on the positions serves both the observation and the xi terms:
        # ||xi_a - xi_o|| <= ||x_a - x_o|| + 2 dt max ||v||, ||xi_a - p|| <= ||x_a - p|| + dt max ||v||
        shift = cfg.dt * float(vel.norm(dim=-1).amax()) if vel.numel() else 0.0
        slots = self._slots(pos, obst, max(con_radius, col_radius) + 2 * shift,
                            ob_radius + shift)
        self._slot_cache = (pos, slots)
        other, valid, ob_idx, ob_ok = slots[0], slots[1], slots[3], slots[4]
        B = pos.shape[0]
        xo = xi.gather(1, other.reshape(B, -1, 1).expand(-1, -1, 2)).view(*other.shape, 2)
        d2 = squared_distance(xi.unsqueeze(2), xo).squeeze(2)
        threshold = cfg.connectivity_threshold + cfg.connectivity_buffer
        if cfg.laplacian_weights == "binary" and threshold <= min_connected_lambda2(cfg.n_agents):
            labels = slot_components(other, valid & (d2 <= con_radius * con_radius))
            low = (labels != 0).any(-1)  # disconnected, as connectivity_penalty decides it
            r_con = -cfg.penalty_connectivity * low.to(xi.dtype)
        else:  # the threshold needs lambda_2 itself: the dense eigen-solve
            r_con, _ = connectivity_penalty(cfg, xi)
        count = (valid & (d2 < col_radius**2)).sum(-1)
        if obst.shape[1]:
            po = obst.gather(1, ob_idx.reshape(B, -1, 1).expand(-1, -1, 2)).view(*ob_idx.shape, 2)
            ob_d2 = squared_distance(xi.unsqueeze(2), po).squeeze(2)
            count = count + (ob_ok & (ob_d2 < ob_radius**2)).sum(-1)
        r_col = -cfg.penalty_collision * count.to(xi.dtype)  # as collision_penalty
        return new, self._finish(new, covered, pos, vel, r_cov, r_con, r_col, None)

    def _slots(self, pos: torch.Tensor, obstacles: torch.Tensor, uav_radius: float,
               obstacle_radius: float) -> tuple:
        """`(other, valid, dist2, ob_index, ob_valid, ob_dist2)`: the UAVs and obstacles near
        each UAV, within at least what the observation and the flags read (`R_c`, `R_s`)."""
        cfg = self.config
        grow = 1.0 + 1e-9  # the rounding of the bounds: a superset, the comparisons decide
        other, valid, d2 = uav_slots(pos, max(cfg.comm_radius, 2 * cfg.uav_radius,
                                              uav_radius) * grow)
        ob_idx, ob_ok, ob_d2 = points_within(
            pos, obstacles, max(cfg.sensing_radius, cfg.obstacle_safe_distance,
                                            obstacle_radius) * grow)
        return other, valid, d2, ob_idx, ob_ok, ob_d2

    def _observe_sparse(self, pos: torch.Tensor, vel: torch.Tensor, s: dict) -> dict:
        """`_observe` above 64 UAVs: connectivity, flags and the local observation's slots
        from radius searches (`R_c`, `R_s`) and a k-d tree of the uncovered PoIs."""
        cfg = self.config
        obst = s["obstacles"]
        rc2 = cfg.comm_radius**2
        cache, self._slot_cache = self._slot_cache, None
        if cache is not None and cache[0] is pos:
            slots = cache[1]
        else:
            slots = self._slots(pos, obst, 0.0, 0.0)
        other, valid, d2, ob_idx, ob_ok, ob_d2 = slots
        labels = slot_components(other, valid & (d2 <= rc2))
        connected = (labels == 0).all(-1, keepdim=True)
        hit = (valid & (d2 < (2 * cfg.uav_radius) ** 2)).flatten(-2).any(-1)
        if obst.shape[1]:
            hit = hit | (ob_ok & (ob_d2 < cfg.obstacle_safe_distance**2)).flatten(-2).any(-1)
        if cfg.observation == "local":
            layout = self.layout
            nbrs = nearest_slots(other, valid, d2, layout.neighbours, cfg.comm_radius)
            pois = nearest_uncovered(pos, s["poi"], s["coverage"] < cfg.coverage_target,
                                     layout.pois)
            obs_slots = nearest_slots(ob_idx, ob_ok, ob_d2, layout.obstacles, cfg.sensing_radius)
            obs, mask, nbr = assemble_local_observation(
                cfg, pos, vel, obst, s["poi"], s["coverage"], nbrs, pois, obs_slots)
            agents = {"observation": obs, "position": pos, "velocity": vel,
                      "observation_mask": mask, "neighbour_index": nbr}
        else:  # the full observation is [N, N] itself
            reach = labels.unsqueeze(-1) == labels.unsqueeze(-2)
            obs = build_observation(cfg, self._others, pos, vel, obst, s["poi"], s["coverage"],
                                    reach, squared_distance(pos, obst))
            agents = {"observation": obs, "position": pos, "velocity": vel}
        out = {
            AGENTS: TensorDict(agents, batch_size=pos.shape[:2], device=self.device),
            "obstacle_position": obst,
            "poi_position": s["poi"],
            "poi_coverage": s["coverage"],
            "coverage_error": coverage_error(s["coverage"], cfg.coverage_target).unsqueeze(-1),
            "connected": connected,
            "collision": hit.unsqueeze(-1),
            "step_count": s["step"].unsqueeze(-1),
        }
        if cfg.reports_lambda2:
            adj = adjacency(pos, cfg.comm_radius, cfg.laplacian_weights)
            out["lambda2"] = algebraic_connectivity(adj).unsqueeze(-1)
        return out

    def predict_step(self, state: TensorDictBase, action: torch.Tensor) -> TensorDictBase:
        """The outcome of applying `action` in `state`, predicted by the model eq. (4)
        (no disturbance), without changing the env: what `step` would return as
        `"next"` (observation, reward, done flags and the true state's keys).

        Args:
            state: true states in the `get_state` layout, any batch shape `[*]` (e.g.
                `state_from_tensordict` of a collected `[B, T]` batch).
            action: `[*, N, 2]` accelerations (norm-clipped to `u_max`, as the env does).

        Returns:
            a `[*]` TensorDict with the keys of the env's `"next"` output.
        """
        cfg = self.config
        shape = state.batch_size
        flat = state.reshape(-1)
        s = {k: flat.get(k).to(self.dtype) if k != "step" else flat.get(k)
             for k in self.STATE_FIELDS}
        u = clip_norm(action.reshape(-1, cfg.n_agents, 2).to(self.dtype), cfg.u_max)
        pos, vel = double_integrator_step(s["position"], s["velocity"], u, cfg.dt, cfg.v_max)
        _, out = self._transition(s, pos, vel)
        return TensorDict(out, batch_size=flat.batch_size, device=pos.device).reshape(shape)

    def _integrate(
        self, pos: torch.Tensor, vel: torch.Tensor, u: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of the UAVs' motion, eq. (4) (`double_integrator_step`); a subclass
        with another motion model overrides it (`PerturbedCoverageEnv`)."""
        return double_integrator_step(pos, vel, u, self.config.dt, self.config.v_max)

    def _observe(self, pos: torch.Tensor, vel: torch.Tensor, s: dict | None = None,
                 poi_sqdist: torch.Tensor | None = None) -> dict:
        cfg = self.config
        s = self._state if s is None else s
        if self._sparse:
            return self._observe_sparse(pos, vel, s)
        d2 = squared_distance(pos)
        adj = adjacency(pos, cfg.comm_radius, cfg.laplacian_weights, sqdist=d2)
        if cfg.observation == "local":
            connected = is_connected(adj).unsqueeze(-1)
        else:
            reach = reachability(adj)
            connected = reach[:, 0, :].all(-1, keepdim=True)
        d2_ob = squared_distance(pos, s["obstacles"])
        if cfg.observation == "local":
            obs, mask, nbr = build_local_observation(
                cfg, pos, vel, s["obstacles"], s["poi"], s["coverage"], d2, d2_ob, poi_sqdist
            )
            agents = {"observation": obs, "position": pos, "velocity": vel,
                      "observation_mask": mask, "neighbour_index": nbr}
        else:
            obs = build_observation(
                cfg, self._others, pos, vel, s["obstacles"], s["poi"], s["coverage"], reach, d2_ob
            )
            agents = {"observation": obs, "position": pos, "velocity": vel}
        out = {
            AGENTS: TensorDict(agents, batch_size=pos.shape[:2], device=self.device),
            "obstacle_position": s["obstacles"],
            "poi_position": s["poi"],
            "poi_coverage": s["coverage"],
            **({"lambda2": algebraic_connectivity(adj).unsqueeze(-1)}
               if cfg.reports_lambda2 else {}),
            "coverage_error": coverage_error(s["coverage"], cfg.coverage_target).unsqueeze(-1),
            "connected": connected,
            "collision": collision_flags(cfg, d2, d2_ob).unsqueeze(-1),
            "step_count": s["step"].unsqueeze(-1),
        }
        return out

    # ------------------------------------------------------------------ helpers
    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    STATE_FIELDS = ("position", "velocity", "obstacles", "poi", "coverage", "step")
    """The fields of the true state: UAV `position`/`velocity [B, N, 2]`,
    `obstacles [B, K, 2]`, `poi [B, M, 2]`, `coverage [B, M]`, `step [B]`."""

    _TD_KEYS = {"position": (AGENTS, "position"), "velocity": (AGENTS, "velocity"),
                "obstacles": "obstacle_position", "poi": "poi_position",
                "coverage": "poi_coverage", "step": "step_count"}

    def get_state(self) -> TensorDictBase:
        """A copy of the true state as a `[B]` TensorDict with the `STATE_FIELDS`.

        With `set_state` this copies an env's state into another batched env, e.g. into
        `R` copies per env for a planner that simulates `R` futures::

            state = env.get_state()                       # [B]
            sim = CoverageEnv(env.config, num_envs=B * R)
            sim.set_state(**state.repeat_interleave(R, 0))  # env b -> sim b*R .. b*R+R-1
        """
        if not self._state:
            self.reset()
        return TensorDict({k: self._state[k].clone() for k in self.STATE_FIELDS},
                          batch_size=self.batch_size, device=self.device)

    @classmethod
    def state_from_tensordict(cls, tensordict: TensorDictBase) -> TensorDictBase:
        """The true state held in an env output (a reset or `"next"` tensordict), in the
        `get_state` layout; what a policy that sees only the tensordict passes to
        `set_state` of a simulation env."""
        missing = [k for k in cls._TD_KEYS.values()
                   if k not in tensordict.keys(include_nested=True)]
        if missing:
            raise KeyError(f"state_from_tensordict: missing key(s) {missing}")
        step = tensordict.get("step_count")
        return TensorDict(
            {k: (tensordict.get(key).reshape(step.shape[:-1]) if k == "step"
                 else tensordict.get(key)) for k, key in cls._TD_KEYS.items()},
            batch_size=step.shape[:-1], device=step.device,
        )

    def set_state(self, **state: torch.Tensor) -> TensorDictBase:
        """Overwrite parts of the true state (the `STATE_FIELDS`) - hand-made test states,
        or a state copied from another env with `get_state`; returns the observation.

        Shapes must match the batch; no safety check is made (shields flag unsafe states).
        """
        valid = set(self.STATE_FIELDS)
        unknown = set(state) - valid
        if unknown:
            raise KeyError(f"unknown state field(s) {sorted(unknown)}; valid: {sorted(valid)}")
        if not self._state:
            self.reset()
        for k, v in state.items():
            ref = self._state[k]
            v = torch.as_tensor(v, device=self.device, dtype=ref.dtype)
            if v.shape != ref.shape:
                raise ValueError(f"state field {k!r}: expected shape {tuple(ref.shape)}, got {tuple(v.shape)}")
            self._state[k] = v.clone()
        s = self._state
        out = self._observe(s["position"], s["velocity"])
        zero = torch.zeros(self.batch_size[0], 1, dtype=torch.bool, device=self.device)
        out.update(done=zero, terminated=zero.clone(), truncated=zero.clone())
        return TensorDict(out, batch_size=self.batch_size, device=self.device)
