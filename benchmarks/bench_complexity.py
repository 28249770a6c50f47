"""Complexity (paper Section V-C): network sizes and FLOPs, and the time per execution step.

Run:
    python benchmarks/bench_complexity.py                    # paper + fast presets, scenarios a-d
    python benchmarks/bench_complexity.py --checkpoint runs/marlsp_a/checkpoints/last.pt

1. **Sizes.** For every preset and scenario the actual actor and critic are built
   (``get_algorithm(cfg.algo).build``) and each agent's network is read back as a
   plain ``nn.Sequential`` (:func:`safe_coverage.deploy.actor.plain_mlp`). Parameters
   are counted from the modules; FLOPs of every fully connected layer are
   ``(2I - 1) O`` (the paper's ref. [39]; biases and activations not counted), and
   ``torch.utils.flop_counter`` (``2 I O`` per layer) cross-checks them. Next to them:
   the paper's formulas ``FLOPs = L(8N + 6M + 4K + 2) - 2`` and
   ``params = L(4N + 3M + 2K + 3) + 2`` (hidden size ``L``), and ref. [39]'s count for
   the network the formulas describe (one hidden layer, input ``4N + 3M + 2K``).
2. **Time per execution step** (scenario ``--timing-scenario``, one episode per repeat,
   one env, ``torch.set_num_threads(--threads)``, medians over every call, then over the
   repeats; process CPU time, because on a shared machine the wall clock mostly measures
   waiting for a core; wall-clock medians are in the JSON): one UAV's
   :class:`~safe_coverage.deploy.UAVController` step (observation + actor +
   decentralized shield of its local team), its parts, the ``torch.export`` actor;
   and the team: the TorchRL policy for all UAVs + the joint shield (+ env step). The
   paper reports 0.006 s per training step, 0.002 s of it for the QP. One gradient
   update of each preset is timed as well (synthetic batch of the preset's size).

Writes ``benchmarks/results/bench_complexity.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import tempfile
import time
from collections import defaultdict
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from safe_coverage.algorithms import get_algorithm
from safe_coverage.deploy import (
    UAVController,
    export_actor,
    load_exported_actor,
    local_information,
    local_observation,
)
from safe_coverage.deploy.actor import plain_mlp
from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import CBFShield
from safe_coverage.training import Trainer, load_config, load_trained, make_env

PAPER_TRAIN_STEP_S = 0.006
PAPER_QP_S = 0.002
G = "agents"


# ------------------------------------------------------------------------------ sizes
def paper_flops(hidden: int, n: int, m: int, k: int) -> int:
    """The paper's FLOPs formula, Section V-C."""
    return hidden * (8 * n + 6 * m + 4 * k + 2) - 2


def paper_params(hidden: int, n: int, m: int, k: int) -> int:
    """The paper's parameter formula, Section V-C."""
    return hidden * (4 * n + 3 * m + 2 * k + 3) + 2


def linear_layers(net: nn.Module) -> list[nn.Linear]:
    return [mod for mod in net.modules() if isinstance(mod, nn.Linear)]


def ref39_flops(widths: list[int]) -> int:
    """Sum of ``(2I - 1) O`` over consecutive layer widths ``[I0, H1, ..., O]``."""
    return sum((2 * i - 1) * o for i, o in zip(widths[:-1], widths[1:]))


def mlp_params(widths: list[int]) -> int:
    return sum((i + 1) * o for i, o in zip(widths[:-1], widths[1:]))


def measure_net(net: nn.Module) -> dict[str, Any]:
    """Parameters, ref. [39] FLOPs and torch's FLOP count of one agent's network."""
    layers = linear_layers(net)
    widths = [layers[0].in_features] + [lin.out_features for lin in layers]
    with FlopCounterMode(display=False) as counter:
        net(torch.zeros(1, widths[0], dtype=layers[0].weight.dtype))
    return {
        "widths": widths,
        "params": sum(p.numel() for p in net.parameters()),
        "flops_ref39": sum((2 * lin.in_features - 1) * lin.out_features for lin in layers),
        "flops_torch_counter": int(counter.get_total_flops()),
    }


def _n_params(params) -> int:
    return sum(v.numel() for v in params.values(True, True) if isinstance(v, nn.Parameter))


def size_row(preset: str, scenario: str) -> dict[str, Any]:
    cfg = load_config(preset, {"scenario": scenario, "num_envs": 1, "progress_bar": False})
    env = make_env(cfg, num_envs=1, seed=0)
    parts = get_algorithm(cfg.algo).build(env, cfg)
    env_cfg = make_config(cfg.scenario, **cfg.env_overrides)
    n, m, k, hidden = env_cfg.n_agents, env_cfg.n_pois, env_cfg.n_obstacles, cfg.hidden
    actor_mlp = parts.policy[0].module
    vn = parts.loss.value_network
    with parts.loss.value_network_params.to_module(vn):
        critic_mlp = vn.module[1].module
        critic = measure_net(plain_mlp(critic_mlp, 0, allow_centralized=True))
    actor = measure_net(plain_mlp(actor_mlp, 0))
    # parameters only (the TanhModule bounds are buffers)
    stored_actor = _n_params(parts.loss.actor_network_params)
    stored_critic = _n_params(parts.loss.value_network_params)
    copies = 1 if cfg.share_params else n
    # forward passes per team step: each agent runs its actor; a shared centralised
    # critic runs once (TorchRL expands its output to every agent), per-agent ones N times
    critic_runs = 1 if cfg.share_params else n
    core = 4 * n + 3 * m + 2 * k
    one_hidden = [core, hidden, 2]
    return {
        "preset": preset,
        "scenario": scenario,
        "N": n,
        "M": m,
        "K": k,
        "hidden": hidden,
        "depth": cfg.depth,
        "share_params": cfg.share_params,
        "obs_dim": actor["widths"][0],
        "obs_core_dim": core,
        "actor": actor,
        "critic": critic,
        "paper_flops": paper_flops(hidden, n, m, k),
        "paper_params": paper_params(hidden, n, m, k),
        "ref39_flops_paper_net": ref39_flops(one_hidden),
        "params_paper_net": mlp_params(one_hidden),
        "stored_actor_params": stored_actor,
        "stored_critic_params": stored_critic,
        "stored_actor_params_check": stored_actor == copies * actor["params"],
        "stored_critic_params_check": stored_critic == copies * critic["params"],
        "team_flops_per_step_actor": n * actor["flops_ref39"],
        "team_flops_per_step_critic": critic_runs * critic["flops_ref39"],
    }


# ----------------------------------------------------------------------------- timing
def median_ms(xs: list[float]) -> float:
    return 1e3 * statistics.median(xs) if xs else float("nan")


class Clock:
    """Wall-clock and process CPU time of every timed call, per label.

    With one torch thread every op runs in this process's thread, so ``time.process_time``
    is the work of the call itself; on a shared machine the wall clock also holds the
    time the process waited for a core (bimodal medians), so both are kept.
    """

    def __init__(self) -> None:
        self.wall: dict[str, list[float]] = defaultdict(list)
        self.cpu: dict[str, list[float]] = defaultdict(list)

    @contextmanager
    def __call__(self, label: str):
        w, c = time.perf_counter(), time.process_time()
        yield
        self.cpu[label].append(time.process_time() - c)
        self.wall[label].append(time.perf_counter() - w)

    def add(self, label: str, cpu: list[float], wall: list[float]) -> None:
        self.cpu[label], self.wall[label] = cpu, wall

    def summary(self) -> dict[str, float]:
        out = {}
        for label in self.cpu:
            out[f"{label}_cpu_ms"] = median_ms(self.cpu[label])
            out[f"{label}_wall_ms"] = median_ms(self.wall[label])
        return out


def time_execution(policy, env_cfg, backend: str, steps: int, seed: int) -> dict[str, Any]:
    """One UAV's controller step (and parts) and the team's policy + joint shield step."""
    n = env_cfg.n_agents
    ctrls = [UAVController(policy, i, config=env_cfg, backend=backend) for i in range(n)]
    clock = Clock()
    qp_uav, qp_team, interv, j_interv = [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        exported = load_exported_actor(
            export_actor(ctrls[0].actor, Path(tmp) / "uav0.pt2", config=env_cfg)
        )
        env = CoverageEnv(env_cfg, seed=seed)
        td = env.reset()
        for _ in range(steps):
            s = td[0]
            actions = torch.empty(1, n, 2)
            for i, ctrl in enumerate(ctrls):
                info = local_information(
                    env_cfg,
                    i,
                    s[G, "position"],
                    s[G, "velocity"],
                    s["obstacle_position"],
                    s["poi_position"],
                    s["poi_coverage"],
                )
                kw = info.as_kwargs()
                with clock("uav_step"):
                    out = ctrl.step(**kw)
                qp_uav.append(out.info["solve_time"] if out.info.get("n_qp", 0) else None)
                interv.append(out.intervened)
                actions[0, i] = out.acceleration
                known = torch.isfinite(info.neighbour_positions).all(-1)
                with clock("uav_observation"):
                    obs = local_observation(
                        env_cfg,
                        i,
                        info.own_position,
                        info.own_velocity,
                        info.neighbour_positions,
                        info.neighbour_velocities,
                        known,
                        info.obstacles,
                        info.poi_positions,
                        info.poi_remaining,
                    )
                o, v = obs.unsqueeze(0), info.own_velocity.unsqueeze(0)
                with torch.no_grad(), clock("uav_actor"):
                    ctrl.actor(o, v)
                if i == 0:
                    with clock("uav_exported_actor"):
                        exported(o, v)
            td.set((G, "action"), actions)
            td = env.step_and_maybe_reset(td)[1]
    # the shield and the controller's glue: the step minus observation and actor, per call
    for kind in ("cpu", "wall"):
        parts = getattr(clock, kind)
        rest = [
            a - b - c
            for a, b, c in zip(parts["uav_step"], parts["uav_observation"], parts["uav_actor"])
        ]
        getattr(clock, kind)["uav_shield"] = rest
    # the team: TorchRL policy for all UAVs + joint shield, then the env step
    shield = CBFShield.for_env(CoverageEnv(env_cfg), mode="joint", backend=backend)
    env = CoverageEnv(env_cfg, seed=seed)
    td = env.reset()
    for _ in range(steps):
        with clock("team_step"):
            with torch.no_grad(), clock("team_policy"):
                td = policy(td)
            with clock("team_joint_shield"):
                out = shield.filter(
                    td[G, "action"], td[G, "position"], td[G, "velocity"], td["obstacle_position"]
                )
            td.set((G, "action"), out.action)
            with clock("team_env_step"):
                td = env.step_and_maybe_reset(td)[1]
        qp_team.append(out.info["solve_time"] if out.info.get("n_qp", 0) else None)
        j_interv.append(float(out.intervened.float().mean()))
    calls = len(clock.cpu["uav_step"])
    solved_uav = [k for k, q in enumerate(qp_uav) if q is not None]
    solved_team = [k for k, q in enumerate(qp_team) if q is not None]
    return {
        "backend": backend,
        "steps": steps,
        "uav_calls": calls,
        **clock.summary(),
        "uav_step_p90_wall_ms": 1e3 * sorted(clock.wall["uav_step"])[int(0.9 * (calls - 1))],
        # calls that solved a QP: the shield's CPU time there, and the solver's own
        # (wall-clock) timer
        "uav_shield_with_qp_cpu_ms": median_ms([clock.cpu["uav_shield"][k] for k in solved_uav]),
        "uav_qp_solve_wall_ms": median_ms([qp_uav[k] for k in solved_uav]),
        "uav_qp_fraction": len(solved_uav) / max(calls, 1),
        "uav_intervention_rate": sum(interv) / max(len(interv), 1),
        "team_joint_shield_with_qp_cpu_ms": median_ms(
            [clock.cpu["team_joint_shield"][k] for k in solved_team]
        ),
        "team_qp_solve_wall_ms": median_ms([qp_team[k] for k in solved_team]),
        "team_qp_fraction": len(solved_team) / max(steps, 1),
        "team_intervention_rate": sum(j_interv) / max(len(j_interv), 1),
    }


def time_update(preset: str, scenario: str, repeats: int, logdir: str) -> dict[str, Any]:
    """One gradient update (actor + critic) of ``preset`` on a synthetic batch."""
    over = {
        "scenario": scenario,
        "num_envs": 1,
        "updates_per_batch": 1,
        "progress_bar": False,
        "logdir": logdir,
        "num_threads": torch.get_num_threads(),
    }
    cfg = load_config(preset, over)
    cfg.buffer_size = 2 * cfg.batch_size
    trainer = Trainer(cfg)
    fake = trainer.env.fake_tensordict()  # [1]
    batch = fake.expand(cfg.batch_size, 1).clone()
    gen = torch.Generator().manual_seed(0)
    for key in ((G, "observation"), ("next", G, "observation")):
        batch.set(key, torch.randn(batch.get(key).shape, generator=gen))
    batch.set((G, "action"), torch.randn(batch.get((G, "action")).shape, generator=gen))
    trainer.buffer.extend(trainer.process_batch(batch))
    trainer.update()  # warm-up
    clock = Clock()
    for _ in range(repeats):
        with clock("update"):
            trainer.update()
    return {"preset": preset, "batch_size": cfg.batch_size, **clock.summary(), "repeats": repeats}


# ------------------------------------------------------------------------------ report
def size_table(rows: list[dict[str, Any]]) -> str:
    head = (
        "| preset | sc. | N | M | K | L | obs (paper) | actor params | paper params | "
        "1-hidden params | actor FLOPs [39] | paper FLOPs | 1-hidden FLOPs [39] | "
        "critic params | critic FLOPs [39] |\n"
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"
    )
    lines = [head]
    for r in rows:
        lines.append(
            f"| {r['preset']} | {r['scenario']} | {r['N']} | {r['M']} | {r['K']} | {r['hidden']} | "
            f"{r['obs_dim']} ({r['obs_core_dim']}) | {r['actor']['params']:,} | {r['paper_params']:,} | "
            f"{r['params_paper_net']:,} | {r['actor']['flops_ref39']:,} | {r['paper_flops']:,} | "
            f"{r['ref39_flops_paper_net']:,} | {r['critic']['params']:,} | "
            f"{r['critic']['flops_ref39']:,} |"
        )
    return "\n".join(lines)


def timing_table(t: dict[str, dict[str, Any]], updates: list[dict[str, Any]]) -> str:
    lines = [
        "CPU time of the process per call, median [ms] (wall-clock medians in the JSON):",
        "",
        "| network | backend | UAV step | obs | actor | exported actor | shield + glue | "
        "... when a QP is solved (share) | team policy | joint shield | ... when a QP is "
        "solved (share) | env step | team step |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name, r in t.items():
        lines.append(
            f"| {name} | {r['backend']} | {r['uav_step_cpu_ms']:.2f} | "
            f"{r['uav_observation_cpu_ms']:.2f} | {r['uav_actor_cpu_ms']:.3f} | "
            f"{r['uav_exported_actor_cpu_ms']:.3f} | {r['uav_shield_cpu_ms']:.2f} | "
            f"{r['uav_shield_with_qp_cpu_ms']:.2f} ({r['uav_qp_fraction']:.0%}) | "
            f"{r['team_policy_cpu_ms']:.2f} | {r['team_joint_shield_cpu_ms']:.2f} | "
            f"{r['team_joint_shield_with_qp_cpu_ms']:.2f} ({r['team_qp_fraction']:.0%}) | "
            f"{r['team_env_step_cpu_ms']:.2f} | {r['team_step_cpu_ms']:.2f} |"
        )
    lines.append(
        f"| paper (Section V-C) | - | - | - | - | - | - | QP {1e3 * PAPER_QP_S:.1f} | - | - | "
        f"QP {1e3 * PAPER_QP_S:.1f} | - | training step {1e3 * PAPER_TRAIN_STEP_S:.1f} |"
    )
    if updates:
        lines.append("")
        lines.append(
            "| preset | batch | one gradient update (actor + critic), CPU [ms] | wall [ms] |"
        )
        lines.append("|---|---:|---:|---:|")
        for u in updates:
            lines.append(
                f"| {u['preset']} | {u['batch_size']} | {u['update_cpu_ms']:.1f} | "
                f"{u['update_wall_ms']:.1f} |"
            )
    return "\n".join(lines)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=["paper", "fast"])
    p.add_argument("--scenarios", nargs="+", default=["a", "b", "c", "d"])
    p.add_argument("--timing-scenario", default="a")
    p.add_argument("--steps", type=int, default=80, help="steps of the timed episode")
    p.add_argument("--backend", default=None, help="QP backend (default: each preset's)")
    p.add_argument(
        "--checkpoint", default=None, help="also time a trained policy (its own scenario is used)"
    )
    p.add_argument("--repeats", type=int, default=3, help="timed episodes per network")
    p.add_argument("--update-repeats", type=int, default=5, help="0: skip the update timing")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/bench_complexity.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)

    rows = [size_row(pr, sc) for pr in args.presets for sc in args.scenarios]
    print(size_table(rows))
    ok = all(r["stored_actor_params_check"] and r["stored_critic_params_check"] for r in rows)
    print(f"stored parameters = agents' copies x module count, for every row: {ok}")

    # the networks to time: each preset's (untrained) on the timing scenario, and a checkpoint
    nets: dict[str, tuple[Any, Any, str]] = {}
    for preset in args.presets:
        cfg = load_config(
            preset,
            {
                "scenario": args.timing_scenario,
                "num_envs": 1,
                "progress_bar": False,
                "seed": args.seed,
            },
        )
        torch.manual_seed(args.seed)
        env = make_env(cfg, num_envs=1, seed=0)
        policy = get_algorithm(cfg.algo).build(env, cfg).policy.eval()
        env_cfg = make_config(cfg.scenario, **cfg.env_overrides)
        nets[f"{preset} (untrained, {args.timing_scenario})"] = (
            policy,
            env_cfg,
            args.backend or cfg.shield_backend,
        )
    if args.checkpoint:
        trained = load_trained(args.checkpoint)
        tc = trained.config
        name = f"{Path(args.checkpoint).parent.parent.name} (trained, {tc.scenario})"
        nets[name] = (
            trained.policy,
            make_config(tc.scenario, **tc.env_overrides),
            args.backend or tc.shield_backend,
        )
    # side by side: every network once per repeat, medians over the repeats' medians
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in nets}
    for _ in range(args.repeats):
        for name, (policy, env_cfg, backend) in nets.items():
            torch.set_num_threads(args.threads)
            runs[name].append(time_execution(policy, env_cfg, backend, args.steps, args.seed))
    timing: dict[str, dict[str, Any]] = {}
    for name, rs in runs.items():
        agg = dict(rs[0])
        for key, val in rs[0].items():
            if isinstance(val, float):
                vals = [r[key] for r in rs if r[key] == r[key]]  # NaN: nothing measured
                agg[key] = statistics.median(vals) if vals else float("nan")
        agg["repeats"] = [{k: v for k, v in r.items() if k.endswith("_ms")} for r in rs]
        timing[name] = agg
    updates: list[dict[str, Any]] = []
    if args.update_repeats:
        with tempfile.TemporaryDirectory() as tmp:
            for preset in args.presets:
                updates.append(
                    time_update(
                        preset, args.timing_scenario, args.update_repeats, str(Path(tmp) / preset)
                    )
                )
                torch.set_num_threads(args.threads)
    print()
    print(timing_table(timing, updates))

    result = {
        "command": "python benchmarks/bench_complexity.py " + " ".join(argv or []),
        "machine": {
            "python": platform.python_version(),
            "torch": torch.__version__,
            "cpu": platform.processor() or platform.machine(),
            "cores": os.cpu_count(),
            "threads": args.threads,
            "load_average": os.getloadavg(),
        },
        "paper": {
            "train_step_s": PAPER_TRAIN_STEP_S,
            "qp_s": PAPER_QP_S,
            "flops": "L(8N+6M+4K+2)-2",
            "params": "L(4N+3M+2K+3)+2",
        },
        "sizes": rows,
        "timing_ms": timing,
        "update": updates,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"\nwrote {out}")
    return result


if __name__ == "__main__":
    main()
