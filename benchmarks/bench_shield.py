"""CBF shield benchmark: time per env step, QPs/s, exact violations, backend agreement, fallbacks.

Run:
    python benchmarks/bench_shield.py                          # 1, 64, 1024, 4096 envs, every backend
    python benchmarks/bench_shield.py --num-envs 1024 --backends torch daqp --repeats 7
    python benchmarks/bench_shield.py --no-compile --no-linearization   # skip those sections

For every mode (``joint``, ``decentralized``), available QP backend and batch size, the
shield filters the same batches of (state, nominal action): states are snapshots of a
shielded random-action rollout of the coverage env (so velocities and spreads are
realistic), nominals are fresh uniform random actions (a random policy, the hardest
case: most agents need a correction). Reported per cell: the median wall time of one
shield call (= one env step of the whole batch), the QP solver's share, QPs/s of the
solver, the max violation of the exact CBF conditions of the executed action (joint
evaluation, whatever the mode), how often the predicted graph disconnects, the max
disagreement with the reference backend's executed action, and the fallback rate.
The shield's own stages are timed too (medians): ``build`` (nominal check, rows,
pruning), ``qp`` (the QP stage: row compaction, constraint generation, backend calls),
of which ``solve`` is inside the backend, and ``certify``. ``torch+compile`` is
``CBFShield(compile=True)`` with the torch backend (the build and certify stages and
the backend's kernels through ``torch.compile``; compilation happens in the warm-up
call and is reported separately). In decentralized mode the torch shield solves with
the planar method (compiled: in the same graph as the build and the certificate);
``torch(enum)`` and ``torch(enum)+compile`` are the previous path side by side
(``backend_settings={"method": "enumerate"}``: row pruning, constraint generation and
the backend's enumeration), unless ``--no-previous``. ``native+compile`` (joint mode)
is the ``native`` backend's C kernel behind the compiled build graph.
Then the connectivity linearisations side by side (``tangent``, the paper's, vs
``conservative``: fallback rate, mean correction, time), env + shield env-steps/s at
``--throughput-envs`` (median of ``--rollout-repeats`` rollouts) and the decentralized
rollout safety rates. Writes
``benchmarks/results/bench_shield.json`` and ``bench_shield.png``.

Backends run side by side in one process, interleaved per repeat, so machine noise
hits them alike. ``--threads`` sets torch's intra-op threads (default 1: on a shared
2-core machine more threads make these small batched ops slower, not faster).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
import warnings
from pathlib import Path

import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv, make_config
from safe_coverage.shield import CBFShield
from safe_coverage.shield.backends import available_backends, unavailable_backends

PAPER_MS_PER_QP = 2.0  # Section V-C: 0.002 s of each 0.006 s training step is the QP
GOALS = {
    "decentralized_torch_1024_ms": 5.0,
    "decentralized_torch_vs_daqp_speedup": 5.0,
    "joint_1024_ms": 10.0,
    "env_plus_shield_steps_per_s_1024": 1e5,
}


def snapshot_batches(scenario: str, num_envs: int, n_batches: int, seed: int):
    """``n_batches`` of ``(u_nominal, x, v, obstacles)`` from a shielded random rollout."""
    base = CoverageEnv(
        config=make_config(scenario), num_envs=num_envs, seed=seed, dtype=torch.float64
    )
    env = TransformedEnv(base, CBFShield.for_env(base, mode="joint", backend="daqp"))
    td = env.reset()
    gen = torch.Generator().manual_seed(seed)
    out = []
    with torch.no_grad():
        for k in range(6 * n_batches):
            spec = env.full_action_spec[("agents", "action")]
            u = (
                torch.rand(spec.shape, generator=gen, dtype=torch.float64) * 2 - 1
            ) * base.config.u_max
            if k % 6 == 5:
                out.append(
                    (
                        u.clone(),
                        td["agents", "position"].clone(),
                        td["agents", "velocity"].clone(),
                        td["obstacle_position"].clone(),
                    )
                )
            td["agents", "action"] = u
            td = env.step(td)["next"]
    return out, base


STAGES = ("time_build", "time_qp", "time_certify", "solve_time")


def time_cell(shield: CBFShield, batches, repeats: int, max_seconds: float):
    """Seconds per call and per stage, the QP counts, the first repeat's outputs, warm-up s."""
    u, x, v, o = batches[0]
    t0 = time.perf_counter()
    shield.filter(u, x, v, o)  # warm-up (also lazy compilation, if any)
    warm = time.perf_counter() - t0
    if shield.compile:  # a second batch size regime may recompile once (dynamic shapes)
        shield.filter(*batches[-1])
        t0 = time.perf_counter()
        shield.filter(u, x, v, o)
        warm = time.perf_counter() - t0
    reps = max(1, repeats if warm * repeats * len(batches) < max_seconds else 1)
    times, n_qp, outs = [], [], []
    stages = {k: [] for k in STAGES}
    for r in range(reps):
        for b in batches:
            t0 = time.perf_counter()
            res = shield.filter(*b)
            times.append(time.perf_counter() - t0)
            for k in STAGES:
                stages[k].append(res.info.get(k, 0.0))
            n_qp.append(res.info["n_qp"])
            if r == 0:
                outs.append(res)
    return times, stages, n_qp, outs, warm


def bench_filter(args, modes, backends, table):
    rows = []
    compiled: dict[str, CBFShield] = {}
    compile_s: dict[str, float] = {}
    for B in args.num_envs:
        batches, base = snapshot_batches(args.scenario, B, args.batches, args.seed)
        N = base.config.n_agents
        for mode in modes:
            shields = {}
            for name in backends:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    shields[name] = CBFShield.for_env(base, mode=mode, backend=name)
            if args.compile and "torch" in backends:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    key = f"{mode}/{B}"
                    sh = compiled.get(mode)
                    if sh is None:  # one compiled shield per mode: compiled once, reused
                        sh = compiled[mode] = CBFShield.for_env(
                            base, mode=mode, backend="torch", compile=True
                        )
                    t0 = time.perf_counter()
                    sh.filter(*batches[0])
                    compile_s[key] = time.perf_counter() - t0
                    shields["torch+compile"] = sh
                    if mode == "decentralized" and args.previous:
                        # the previous decentralized path, side by side: the backend's
                        # enumeration with row pruning and constraint generation
                        prev = compiled.get("previous")
                        if prev is None:
                            prev = compiled["previous"] = CBFShield.for_env(
                                base,
                                mode=mode,
                                backend="torch",
                                compile=True,
                                backend_settings={"method": "enumerate", "compile": True},
                            )
                        prev.filter(*batches[0])
                        shields["torch(enum)"] = CBFShield.for_env(
                            base,
                            mode=mode,
                            backend="torch",
                            backend_settings={"method": "enumerate"},
                        )
                        shields["torch(enum)+compile"] = prev
            if args.compile and "native" in backends and mode == "joint":
                # the native kernel behind the compiled build graph
                key = f"native/{B}"
                sh = compiled.get("native")
                if sh is None:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        sh = compiled["native"] = CBFShield.for_env(
                            base, mode=mode, backend="native", compile=True
                        )
                t0 = time.perf_counter()
                sh.filter(*batches[0])
                compile_s[key] = time.perf_counter() - t0
                shields["native+compile"] = sh
            ref_out = (
                time_cell(shields[args.reference], batches, 1, 0.0)[3]
                if args.reference in shields
                else None
            )
            for name, sh in shields.items():
                times, stages, n_qp, outs, _ = time_cell(
                    sh, batches, args.repeats, args.max_seconds
                )
                viol, broken, fb, interv, disagree = 0.0, 0, 0, 0, 0.0
                for k, (b, res) in enumerate(zip(batches, outs)):
                    w, br = sh.violations(res.action, b[1], b[2], b[3])
                    viol = max(viol, w.max().item())
                    broken += int(br.sum())
                    fb += int(res.fallback.sum())
                    interv += int(res.intervened.sum())
                    if ref_out is not None:
                        disagree = max(
                            disagree, (res.action - ref_out[k].action).abs().max().item()
                        )
                med = statistics.median(times)
                med_solve = statistics.median(stages["solve_time"])
                qp_count = statistics.median(n_qp)
                n_problems = B * (N if mode == "decentralized" else 1)
                row = {
                    "mode": mode,
                    "backend": name,
                    "num_envs": B,
                    "n_agents": N,
                    "median_ms_per_step": 1e3 * med,
                    "min_ms_per_step": 1e3 * min(times),
                    "median_solve_ms": 1e3 * med_solve,
                    "median_build_ms": 1e3 * statistics.median(stages["time_build"]),
                    "median_qp_stage_ms": 1e3 * statistics.median(stages["time_qp"]),
                    "median_certify_ms": 1e3 * statistics.median(stages["time_certify"]),
                    "median_own_ms": 1e3
                    * statistics.median([t - sv for t, sv in zip(times, stages["solve_time"])]),
                    "qps_solved_per_step": qp_count,
                    "qp_per_s": (qp_count / med_solve) if med_solve > 0 else None,
                    "ms_per_qp_amortised": 1e3 * med / n_problems,
                    "ratio_to_paper_2ms_per_qp": (1e3 * med / n_problems) / PAPER_MS_PER_QP,
                    "max_exact_violation": viol,
                    "graph_disconnected_rate": broken / (B * len(batches)),
                    "max_disagreement_vs_reference": disagree if ref_out is not None else None,
                    "fallback_rate": fb / (B * len(batches)),
                    "mean_correction": statistics.mean(r.correction.mean().item() for r in outs),
                    "intervened_rate": interv / (B * N * len(batches)),
                    "samples": len(times),
                }
                if name == "torch+compile":
                    row["compile_s"] = compile_s.get(f"{mode}/{B}")
                if name == "native+compile":
                    row["compile_s"] = compile_s.get(f"native/{B}")
                rows.append(row)
                table(row)
    return rows


def bench_linearization(args, table):
    """Connectivity rows ``tangent`` (paper) vs ``conservative``: fallbacks, correction, time."""
    rows = []
    for B in args.linearization_envs:
        batches, base = snapshot_batches(args.scenario, B, args.batches, args.seed + 1)
        for mode in args.modes:
            for backend in ("torch", args.reference):
                for lin in ("tangent", "conservative"):
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        sh = CBFShield.for_env(
                            base, mode=mode, backend=backend, connectivity_linearization=lin
                        )
                    times, stages, _, outs, _ = time_cell(
                        sh, batches, args.repeats, args.max_seconds
                    )
                    viol = max(
                        sh.violations(r.action, *b[1:])[0].max().item()
                        for r, b in zip(outs, batches)
                    )
                    row = {
                        "mode": mode,
                        "backend": backend,
                        "num_envs": B,
                        "linearization": lin,
                        "fallback_rate": statistics.mean(
                            r.fallback.float().mean().item() for r in outs
                        ),
                        "mean_correction": statistics.mean(
                            r.correction.mean().item() for r in outs
                        ),
                        "intervened_rate": statistics.mean(
                            r.intervened.float().mean().item() for r in outs
                        ),
                        "max_exact_violation": viol,
                        "median_ms_per_step": 1e3 * statistics.median(times),
                        "median_solve_ms": 1e3 * statistics.median(stages["solve_time"]),
                    }
                    rows.append(row)
                    table(row)
    return rows


def bench_rollout(args):
    """env + shield env-steps/s (torch backend; native in joint mode) and the safety rates."""
    B = args.throughput_envs
    out = {}
    raw = CoverageEnv(config=make_config(args.scenario), num_envs=B, seed=args.seed)

    def timed(env):
        """Median env-steps/s over ``--rollout-repeats`` rollouts, and the last rollout."""
        rates = []
        for _ in range(args.rollout_repeats):
            t0 = time.perf_counter()
            td = env.rollout(args.rollout_steps, break_when_any_done=False)
            rates.append(B * args.rollout_steps / (time.perf_counter() - t0))
        return statistics.median(rates), rates, td

    with torch.no_grad():
        raw.rollout(3, break_when_any_done=False)
        out["env_only_steps_per_s"], out["env_only_steps_per_s_all"], _ = timed(raw)
    variants = [("joint", "torch", False), ("decentralized", "torch", False)]
    if args.compile:
        variants += [("joint", "torch", True), ("decentralized", "torch", True)]
    if "native" in available_backends():
        variants += [("joint", "native", False)] + (
            [("joint", "native", True)] if args.compile else []
        )
    for mode, backend, comp in variants:
        base = CoverageEnv(config=make_config(args.scenario), num_envs=B, seed=args.seed)
        env = TransformedEnv(
            base,
            CBFShield.for_env(base, mode=mode, backend=backend, compile=comp),
        )
        with torch.no_grad():
            env.rollout(3, break_when_any_done=False)
            rate, rates, td = timed(env)
        label = mode + ("" if backend == "torch" else f"/{backend}") + ("+compile" if comp else "")
        out[label] = {
            "steps_per_s": rate,
            "steps_per_s_all": rates,
            "env_steps": B * args.rollout_steps,
            "collision_rate": td["next", "collision"].float().mean().item(),
            "disconnected_rate": (~td["next", "connected"]).float().mean().item(),
            "max_speed": td["next", "agents", "velocity"].norm(dim=-1).max().item(),
            "fallback_rate": td["next", "shield_fallback"].float().mean().item(),
            "intervened_rate": td["next", "agents", "shield_intervened"].float().mean().item(),
        }
        r = out[label]
        print(
            f"  env + shield ({label:21s}, {B} envs): {r['steps_per_s']:10.0f} env-steps/s   "
            f"collisions {r['collision_rate']:.2e}  disconnected {r['disconnected_rate']:.2e}  "
            f"fallback {r['fallback_rate']:.3f}"
        )
    print(f"  env only ({B} envs): {out['env_only_steps_per_s']:10.0f} env-steps/s")
    return out


def plot(rows, goals, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), sharey=True)
    names = sorted({r["backend"] for r in rows})
    color = {name: f"C{i % 10}" for i, name in enumerate(names)}  # one colour per backend
    for ax, mode in zip(axes, ("joint", "decentralized")):
        for name in names:
            pts = sorted(
                (r["num_envs"], r["median_ms_per_step"])
                for r in rows
                if r["mode"] == mode and r["backend"] == name
            )
            if pts:
                ax.plot(*zip(*pts), marker="o", label=name, color=color[name])
        goal = goals["joint_1024_ms"] if mode == "joint" else goals["decentralized_torch_1024_ms"]
        ax.axhline(goal, color="gray", ls="--", lw=0.8)
        ax.annotate(f"goal {goal:g} ms @1024", (1, goal), fontsize=8, color="gray", va="bottom")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("num_envs (batch size)")
        ax.set_title(f"{mode} shield, time per env step")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("median ms per step (whole batch)")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--num-envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    p.add_argument("--modes", nargs="+", default=["joint", "decentralized"])
    p.add_argument("--backends", nargs="+", default=None, help="default: every available backend")
    p.add_argument("--reference", default="daqp", help="backend the others are compared with")
    p.add_argument("--scenario", default="a")
    p.add_argument("--batches", type=int, default=3, help="state snapshots per cell")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--max-seconds", type=float, default=20.0, help="no repeats for a cell slower than this"
    )
    p.add_argument("--throughput-envs", type=int, default=1024)
    p.add_argument("--rollout-steps", type=int, default=50)
    p.add_argument(
        "--rollout-repeats", type=int, default=3, help="rollouts per variant (median reported)"
    )
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--no-compile", dest="compile", action="store_false", help="skip the torch+compile cells"
    )
    p.add_argument(
        "--no-previous",
        dest="previous",
        action="store_false",
        help="skip the previous decentralized path (torch enumeration) cells",
    )
    p.add_argument(
        "--no-linearization",
        dest="linearization",
        action="store_false",
        help="skip the tangent-vs-conservative comparison",
    )
    p.add_argument("--linearization-envs", type=int, nargs="+", default=[1024])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="benchmarks/results/bench_shield.json")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    load_start = os.getloadavg() if hasattr(os, "getloadavg") else None
    backends = args.backends or available_backends()
    missing = unavailable_backends()
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), {platform.processor() or platform.machine()}"
        + (f", load average {load_start[0]:.2f}" if load_start else "")
    )
    print(f"backends: {backends}" + (f"; unavailable: {missing}" if missing else ""))
    hdr = (
        f"{'mode':13s} {'backend':19s} {'envs':>5s} {'ms/step':>9s} {'build':>7s} {'qp':>8s} "
        f"{'solve':>8s} {'certify':>7s} {'own':>7s} {'QPs':>6s} {'x paper':>8s} {'max viol':>9s} "
        f"{'disconn':>8s} {'vs ref':>9s} {'fallback':>8s} {'corr':>6s}"
    )
    print(hdr)
    print("-" * len(hdr))

    def table(r):
        ref = (
            f"{r['max_disagreement_vs_reference']:9.1e}"
            if r["max_disagreement_vs_reference"] is not None
            else f"{'-':>9s}"
        )
        print(
            f"{r['mode']:13s} {r['backend']:19s} {r['num_envs']:5d} {r['median_ms_per_step']:9.2f} "
            f"{r['median_build_ms']:7.2f} {r['median_qp_stage_ms']:8.2f} {r['median_solve_ms']:8.2f} "
            f"{r['median_certify_ms']:7.2f} {r['median_own_ms']:7.2f} {int(r['qps_solved_per_step']):6d} "
            f"{r['ratio_to_paper_2ms_per_qp']:8.3f} {r['max_exact_violation']:9.1e} "
            f"{r['graph_disconnected_rate']:8.4f} {ref} {r['fallback_rate']:8.3f} {r['mean_correction']:6.3f}",
            flush=True,
        )

    rows = bench_filter(args, args.modes, backends, table)
    lin_rows = []
    if args.linearization:
        print("\nconnectivity linearisation (same states and nominals):")
        print(
            f"{'mode':13s} {'backend':8s} {'envs':>5s} {'rows':12s} {'fallback':>8s} {'corr':>7s} "
            f"{'interv':>7s} {'max viol':>9s} {'ms/step':>8s} {'solve':>8s}"
        )

        def lin_table(r):
            print(
                f"{r['mode']:13s} {r['backend']:8s} {r['num_envs']:5d} {r['linearization']:12s} "
                f"{r['fallback_rate']:8.3f} {r['mean_correction']:7.4f} {r['intervened_rate']:7.3f} "
                f"{r['max_exact_violation']:9.1e} {r['median_ms_per_step']:8.2f} {r['median_solve_ms']:8.2f}",
                flush=True,
            )

        lin_rows = bench_linearization(args, lin_table)
    print("\nenv + shield rollouts (random actions):")
    rollout = bench_rollout(args)

    def cell(mode, backend, B):
        for r in rows:
            if (r["mode"], r["backend"], r["num_envs"]) == (mode, backend, B):
                return r
        return None

    measured = {}
    dd = cell("decentralized", "daqp", 1024)
    for suffix, label in (("", "torch"), ("_compiled", "torch+compile")):
        dt = cell("decentralized", label, 1024)
        jt = cell("joint", label, 1024)
        if dt:
            measured["decentralized_torch_1024_ms" + suffix] = dt["median_ms_per_step"]
        if dt and dd:
            measured["decentralized_torch_vs_daqp_speedup" + suffix] = (
                dd["median_ms_per_step"] / dt["median_ms_per_step"]
            )
        if jt:
            measured["joint_1024_ms" + suffix] = jt["median_ms_per_step"]
        jn = cell("joint", label.replace("torch", "native"), 1024)
        if jn:
            measured["joint_1024_ms_native" + suffix] = jn["median_ms_per_step"]
    best_joint = min(
        (r for r in rows if r["mode"] == "joint" and r["num_envs"] == 1024),
        key=lambda r: r["median_ms_per_step"],
        default=None,
    )
    if best_joint:
        measured["joint_1024_best_backend"] = best_joint["backend"]
        measured["joint_1024_best_ms"] = best_joint["median_ms_per_step"]
    if args.throughput_envs == 1024:
        measured["env_plus_shield_steps_per_s_1024"] = max(
            r["steps_per_s"] for k, r in rollout.items() if isinstance(r, dict)
        )
    print("\ngoals (measured side by side in this run):")
    verdict = {}
    for k, value in measured.items():
        base_key = k.removesuffix("_compiled").removesuffix("_native")
        if base_key not in GOALS:
            continue
        goal = GOALS[base_key]
        ok = value >= goal if ("speedup" in k or "steps_per_s" in k) else value <= goal
        verdict[k] = ok
        print(
            f"  {k:40s} goal {goal:>10g}  measured {measured[k]:>12.3f}  {'MET' if ok else 'NOT MET'}"
        )
    if "joint_1024_best_ms" in measured:
        print(
            f"  (fastest joint backend at 1024 envs: {measured['joint_1024_best_backend']}, "
            f"{measured['joint_1024_best_ms']:.2f} ms)"
        )
    for r in rows:
        if r["backend"] == "torch" and r["num_envs"] == 1024:
            print(
                f"  paper: 2 ms per QP; ours ({r['mode']}, torch, 1024 envs): {r['ms_per_qp_amortised']:.4f} ms "
                f"per QP amortised = {r['ratio_to_paper_2ms_per_qp']:.4f} x the paper's"
            )
    result = {
        "meta": {
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "machine": platform.machine(),
            "processor": platform.processor(),
            "python": platform.python_version(),
            "scenario": args.scenario,
            "reference_backend": args.reference,
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "command": "python benchmarks/bench_shield.py " + " ".join(argv or []),
            "load_average_start": load_start,
            "load_average_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "unavailable_backends": missing,
        },
        "rows": rows,
        "linearization": lin_rows,
        "rollout": rollout,
        "goals": GOALS,
        "measured": measured,
        "goals_met": verdict,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    plot(rows, GOALS, out.with_suffix(".png"))
    print(f"\nwrote {out} and {out.with_suffix('.png')}")
    return result


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
