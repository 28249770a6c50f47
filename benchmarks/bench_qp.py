"""Benchmark every QP backend side by side on shield-shaped batches.

For each backend, problem shape (``n=2`` decentralized shield, ``n=8`` joint shield of
4 agents by default) and batch size it reports the median wall time per batch, the
time per QP, the largest disagreement with a tight reference (DAQP at 1e-12
tolerances) and the failure rate (status not ``SOLVED`` on problems that are feasible
by construction). The ``torch`` backend is also timed compiled (``torch.compile``;
the untimed first call, which includes compilation, is reported as ``first_call_s``),
and with ``method="ipm"`` as ``torch(ipm)`` beside its default method (enumeration for
``n <= 2``, the dual active set above).

Per-QP loop backends are timed on at most ``--loop-cap`` QPs of a larger batch and
the batch time is extrapolated linearly (marked ``*`` in the table and
``"extrapolated_from"`` in the JSON); their disagreement and failure rate are measured
on that subset.

``--joint-scale`` is the sparse, large-team section: whole joint shield steps (one QP over
the 2N inputs of one env of ``make_config("swarmN")``, spanning-tree connectivity edges) on
states of a shielded rollout, for every backend that runs, with the dense pairs
(``pairs="dense"``, up to ``--joint-dense-max`` agents) and the sparse ones
(``pairs="exact"``), the sparse-input backends both with ``scipy.sparse.csc_matrix`` input
(their default from 64 variables) and with dense arrays. It reports the median ms per step,
the QP stage's share, the rows of the largest QP call and the largest difference from the
reference action (DAQP with the dense pairs where they run, else with the sparse ones).

Usage::

    python benchmarks/bench_qp.py                       # default sweep
    python benchmarks/bench_qp.py --batch-sizes 1 64 --repeats 3 --backends torch daqp
    python benchmarks/bench_qp.py --native-defaults     # loop backends at solver defaults
    OMP_NUM_THREADS=1 python benchmarks/bench_qp.py --joint-scale --threads 1 --markdown
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch

from safe_coverage.shield.backends import available_backends, get_backend, unavailable_backends
from safe_coverage.shield.qp import QPProblem

#: Each solver's own defaults (as shipped), for ``--native-defaults`` comparisons.
NATIVE_DEFAULTS: dict[str, dict[str, Any]] = {
    "daqp": {"primal_tol": 1e-6, "dual_tol": 1e-12, "iter_limit": 1000},
    "proxqp": {
        "eps_abs": 1e-5,
        "eps_rel": 0.0,
        "eps_primal_inf": 1e-4,
        "eps_dual_inf": 1e-4,
        "check_duality_gap": False,
        "eps_duality_gap_abs": 1e-4,
        "eps_duality_gap_rel": 0.0,
        "max_iter": 10_000,
        "initial_guess": "EQUALITY_CONSTRAINED_INITIAL_GUESS",
    },
    "piqp": {
        "eps_abs": 1e-8,
        "eps_rel": 1e-9,
        "eps_duality_gap_abs": 1e-8,
        "eps_duality_gap_rel": 1e-9,
        "max_iter": 250,
    },
    "osqp": {
        "eps_abs": 1e-3,
        "eps_rel": 1e-3,
        "max_iter": 4000,
        "polishing": False,
        "polish_refine_iter": 3,
        "adaptive_rho_interval": 50,
    },
    "clarabel": {"tol_feas": 1e-8, "tol_gap_abs": 1e-8, "tol_gap_rel": 1e-8, "max_iter": 200},
}
NATIVE_DEFAULTS["proxqp-batch"] = NATIVE_DEFAULTS["proxqp"]


def make_problem(
    B: int, n: int, m: int, *, seed: int = 0, inactive: float = 0.2, dtype=torch.float64
) -> QPProblem:
    """Feasible shield-shaped projection QPs (a known "stop" point satisfies every row).

    Args:
        B: batch size.
        n: variables (2 per agent).
        m: rows per QP (a fraction ``inactive`` of them masked out).
        seed: RNG seed.
        inactive: probability that a row is inactive.
        dtype: floating dtype.

    Returns:
        A :class:`QPProblem` with ``P = I``.
    """
    g = torch.Generator().manual_seed(seed)
    u0 = 0.5 * torch.randn(B, n, generator=g, dtype=dtype)
    G = torch.randn(B, m, n, generator=g, dtype=dtype)
    h = (G @ u0.unsqueeze(-1)).squeeze(-1) + torch.rand(B, m, generator=g, dtype=dtype)
    u_nom = 2.0 * torch.randn(B, n, generator=g, dtype=dtype)
    mask = torch.rand(B, m, generator=g) >= inactive
    return QPProblem.projection(u_nom, G, h, mask)


def _time(backend, problem: QPProblem, repeats: int) -> tuple[float, float, Any]:
    """``(median seconds, first-call seconds, last solution)``; the first call is not timed."""
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        backend.solve(problem)  # warm-up: allocations, lazy imports, compilation
    first = time.perf_counter() - t0
    for w in caught:
        if "running eager" in str(w.message):
            print(f"# {backend!r}: torch.compile failed, timings are eager", file=sys.stderr)
    times, sol = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        sol = backend.solve(problem)
        times.append(time.perf_counter() - t0)
    return statistics.median(times), first, sol


def run(args: argparse.Namespace) -> dict[str, Any]:
    names = args.backends or available_backends()
    variants: list[tuple[str, str, dict[str, Any]]] = []  # (label, backend, settings)
    for name in names:
        settings = NATIVE_DEFAULTS.get(name, {}) if args.native_defaults else {}
        if args.native_defaults and name not in NATIVE_DEFAULTS:
            continue
        variants.append((name, name, settings))
        if name == "torch":  # the IPM beside the default method (active set for n > 2)
            variants.append(("torch(ipm)", "torch", {"method": "ipm"}))
        if name == "torch" and args.compile:
            variants.append(("torch+compile", "torch", {"compile": True}))
    reference = get_backend("daqp", primal_tol=1e-12, dual_tol=1e-12)
    rows: list[dict[str, Any]] = []
    for n, m in args.shapes:
        for B in args.batch_sizes:
            problem = make_problem(B, n, m, seed=1000 * n + m + B)
            ref = reference.solve(problem)
            for label, name, settings in variants:
                backend = get_backend(name, **settings)
                loop = not type(backend).batched
                sub_B = min(B, args.loop_cap) if loop else B
                sub = problem[:sub_B] if sub_B < B else problem
                t_sub, first, sol = _time(backend, sub, args.repeats)
                t_batch = t_sub * B / sub_B
                err = (sol.x - ref.x[:sub_B]).abs().amax(-1)
                failed = ~sol.solved
                row = {
                    "backend": label,
                    "n": n,
                    "m": m,
                    "batch_size": B,
                    "median_batch_s": t_batch,
                    "us_per_qp": 1e6 * t_batch / B,
                    "max_abs_err": float(err.max()),
                    "max_abs_err_solved": float(err[~failed].max())
                    if bool((~failed).any())
                    else None,
                    "failure_rate": float(failed.double().mean()),
                    "failures": int(failed.sum()),
                    "timed_qps": sub_B,
                    "extrapolated_from": sub_B if sub_B < B else None,
                    "first_call_s": first,
                    "repeats": args.repeats,
                    "settings": {k: repr(v) for k, v in backend.settings.items()},
                }
                rows.append(row)
                print(_format_row(row), flush=True)
    return {
        "meta": {
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "reference": "daqp primal_tol=1e-12 dual_tol=1e-12",
            "native_defaults": args.native_defaults,
            "unavailable_backends": unavailable_backends(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
        "results": rows,
    }


HEADER = (
    f"{'backend':<14} {'n':>2} {'m':>3} {'batch':>5} {'median/batch':>13} {'us/QP':>9} "
    f"{'max|x-ref|':>10} {'failed':>9}"
)


def _format_row(row: dict[str, Any]) -> str:
    t = row["median_batch_s"]
    t_str = f"{t * 1e3:.3f} ms" if t < 1 else f"{t:.3f} s"
    star = "*" if row["extrapolated_from"] else " "
    return (
        f"{row['backend']:<14} {row['n']:>2} {row['m']:>3} {row['batch_size']:>5} "
        f"{t_str:>12}{star} {row['us_per_qp']:>9.1f} {row['max_abs_err']:>10.1e} "
        f"{row['failures']:>4}/{row['timed_qps']:<4}"
    )


def markdown_table(result: dict[str, Any]) -> str:
    """The results as a Markdown table (what ``docs/backends.md`` quotes)."""
    lines = [
        "| backend | n | m | batch | median / batch | µs / QP | max abs err vs ref | failed |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in result["results"]:
        t = r["median_batch_s"]
        t_str = f"{t * 1e3:.2f} ms" if t < 1 else f"{t:.2f} s"
        if r["extrapolated_from"]:
            t_str += (
                f" (×{r['batch_size'] // r['extrapolated_from']} from {r['extrapolated_from']})"
            )
        lines.append(
            f"| {r['backend']} | {r['n']} | {r['m']} | {r['batch_size']} | {t_str} | "
            f"{r['us_per_qp']:.1f} | {r['max_abs_err']:.1e} | {r['failures']}/{r['timed_qps']} |"
        )
    return "\n".join(lines)


def _shape(text: str) -> tuple[int, int]:
    n, _, m = text.partition("x")
    return int(n), int(m)


# --- the sparse, large-team section: whole joint shield steps ----------------------------------
def _joint_states(n: int, seed: int):
    """`(x, v, obstacles, cfg, env)` of one env of `swarmN` after six steps of a
    decentralized-shielded random rollout (a safe state, in motion)."""
    from torchrl.envs import TransformedEnv

    from safe_coverage.envs import CoverageEnv, make_config
    from safe_coverage.shield import CBFShield

    cfg = make_config(f"swarm{n}")
    env = CoverageEnv(cfg, num_envs=1, seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sh = CBFShield.for_env(env, mode="decentralized", connectivity_edges="mst")
    tenv = TransformedEnv(env, sh)
    gen = torch.Generator().manual_seed(seed)
    td = tenv.reset()
    for _ in range(6):
        x = td["agents", "position"]
        td["agents", "action"] = cfg.u_max * (2 * torch.rand(x.shape, generator=gen) - 1).to(
            x.dtype
        )
        td = tenv.step(td)["next"]
    x, v = td["agents", "position"], td["agents", "velocity"]
    return x, v, td["obstacle_position"], cfg, env


def _joint_nominal(name: str, x, v, cfg, seed: int) -> torch.Tensor:
    if name == "random":
        gen = torch.Generator().manual_seed(seed + 7)
        return 2 * cfg.u_max * (torch.rand(x.shape, generator=gen, dtype=torch.float64) - 0.5)
    to_c = x.mean(1, keepdim=True) - x  # converging: full acceleration to the centre
    return 2 * cfg.u_max * to_c / to_c.norm(dim=-1, keepdim=True).clamp_min(1e-9) - v / cfg.dt


def run_joint_scale(args: argparse.Namespace) -> dict[str, Any]:
    from safe_coverage.shield import CBFShield

    names = args.backends or [
        b for b in available_backends() if b not in ("native", "proxqp-batch")
    ]
    rows: list[dict[str, Any]] = []
    for n in args.joint_sizes:
        x, v, obs, cfg, env = _joint_states(n, args.seed)
        variants: list[tuple[str, str, str]] = []  # (backend, pairs, matrices)
        for name in names:
            sparse_in = bool(getattr(get_backend(name), "sparse_input", False))
            pair_rules = ["exact"] + (["dense"] if n <= args.joint_dense_max else [])
            for pairs in pair_rules:
                variants.append((name, pairs, "csc" if sparse_in else "dense"))
                if sparse_in:
                    variants.append((name, pairs, "dense"))
        ref_pairs = "dense" if n <= args.joint_dense_max else "exact"
        for nominal in args.joint_nominals:
            u = _joint_nominal(nominal, x, v, cfg, args.seed)
            ref = None
            for name, pairs, matrices in [("daqp", ref_pairs, "dense"), *variants]:
                backend = get_backend(name)
                if matrices == "dense" and hasattr(backend, "sparse_min_vars"):
                    backend.sparse_min_vars = float("inf")
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        sh = CBFShield.for_env(
                            env,
                            mode="joint",
                            backend=backend,
                            pairs=pairs,
                            connectivity_edges="mst",
                        )
                except (ValueError, ImportError) as err:
                    print(f"  skip {name} pairs={pairs} at N={n}: {err}")
                    continue
                times, qp_times = [], []
                out = sh.filter(u, x, v, obs)  # warm-up (and the dense pair index, built once)
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    out = sh.filter(u, x, v, obs)
                    times.append(time.perf_counter() - t0)
                    qp_times.append(out.info["time_qp"])
                if ref is None:
                    ref = out.action
                    continue
                row = {
                    "n_agents": n,
                    "nominal": nominal,
                    "backend": name,
                    "pairs": pairs,
                    "matrices": matrices,
                    "median_ms": 1e3 * statistics.median(times),
                    "median_qp_ms": 1e3 * statistics.median(qp_times),
                    "qp_rows": int(out.info["qp_rows"]),
                    "qp_calls": int(out.info["qp_calls"]),
                    "intervened": int(out.intervened.sum()),
                    "fallback": bool(out.fallback.any()),
                    "max_abs_diff_vs_ref": float((out.action - ref).abs().max()),
                    "repeats": args.repeats,
                }
                rows.append(row)
                print(
                    f"N={n:<4} {nominal:<10} {name:<9} pairs={pairs:<5} {matrices:<5} "
                    f"{row['median_ms']:9.1f} ms  qp {row['median_qp_ms']:8.1f} ms  "
                    f"rows {row['qp_rows']:>5}  fallback {row['fallback']!s:<5} "
                    f"|a-ref| {row['max_abs_diff_vs_ref']:.1e}",
                    flush=True,
                )
    return {
        "meta": {
            "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
            "torch": torch.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
            "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None,
            "reference": f"daqp, pairs='dense' up to {args.joint_dense_max} agents, else 'exact'",
            "unavailable_backends": unavailable_backends(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        },
        "results": rows,
    }


def joint_markdown_table(result: dict[str, Any]) -> str:
    """The `--joint-scale` results as a Markdown table (what ``docs/backends.md`` quotes)."""
    lines = [
        "| N | nominal | backend | pairs | matrices | ms / step | of which QP | rows | "
        "max abs diff vs ref | fallback |",
        "|---:|---|---|---|---|---:|---:|---:|---:|---|",
    ]
    for r in result["results"]:
        lines.append(
            f"| {r['n_agents']} | {r['nominal']} | {r['backend']} | {r['pairs']} | "
            f"{r['matrices']} | {r['median_ms']:.1f} | {r['median_qp_ms']:.1f} | {r['qp_rows']} | "
            f"{r['max_abs_diff_vs_ref']:.1e} | {'yes' if r['fallback'] else 'no'} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per cell (median)")
    parser.add_argument(
        "--out", type=Path, default=Path(__file__).parent / "results" / "bench_qp.json"
    )
    parser.add_argument("--backends", nargs="+", default=None, help="default: all available")
    parser.add_argument(
        "--shapes", type=_shape, nargs="+", default=[(2, 20), (8, 60)], help="NxM: variables x rows"
    )
    parser.add_argument("--loop-cap", type=int, default=256, help="max QPs timed for loop backends")
    parser.add_argument(
        "--no-compile", dest="compile", action="store_false", help="skip torch+compile"
    )
    parser.add_argument(
        "--native-defaults", action="store_true", help="loop backends at solver defaults"
    )
    parser.add_argument("--markdown", action="store_true", help="also print a Markdown table")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch.set_num_threads (default: torch's choice)"
    )
    parser.add_argument(
        "--joint-scale",
        action="store_true",
        help="the sparse, large-team section (joint shield steps)",
    )
    parser.add_argument("--joint-sizes", type=int, nargs="+", default=[64, 256])
    parser.add_argument(
        "--joint-dense-max", type=int, default=64, help="pairs='dense' up to this many agents"
    )
    parser.add_argument(
        "--joint-nominals",
        nargs="+",
        default=["random", "converging"],
        choices=["random", "converging"],
    )
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.joint_scale:
        out = args.out
        if out == parser.get_default("out"):
            out = out.with_name("bench_qp_joint_scale.json")
        result = run_joint_scale(args)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(result, indent=2) + "\n")
        if args.markdown:
            print(joint_markdown_table(result))
        print(f"# wrote {out}")
        return
    print(HEADER)
    result = run(args)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    if args.markdown:
        print(markdown_table(result))
    print(f"# wrote {args.out}  (* = extrapolated from --loop-cap QPs)")


if __name__ == "__main__":
    main()
