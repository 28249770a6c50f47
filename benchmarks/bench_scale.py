"""Teams of any size: ms per step, agent-steps/s and peak memory of the env, the shield and both.

Run:
    OMP_NUM_THREADS=1 python benchmarks/bench_scale.py                 # the table in docs/shield.md
    OMP_NUM_THREADS=1 python benchmarks/bench_scale.py --sizes 4 16 64 --repeats 3
    OMP_NUM_THREADS=1 python benchmarks/bench_scale.py --referee --referee-sizes 256 1024

At every team size `N` (`--sizes`, default 4, 16, 64, 256, 1024) the batch is
`B = --agents // N` envs (default `B x N = 1024` agents: 256 envs of 4 ... one env of
1024, which is the "one env of 1024" row), on the swarm scenario of that size
(`make_config("swarm<N>")`; scenario (a) for `N = 4`). Each row is one of

- `env`: `CoverageEnv.step` alone, random accelerations;
- `shield <mode> <backend>`: `CBFShield.filter` alone on states of the env's rollout
  with fresh random nominals: decentralized with `pairs="auto"` (dense up to 64 agents,
  the exact cut above) on `--backends` (every backend runs decentralized mode: the torch
  backend's planar steps, the others through constraint generation), joint mode with
  the torch backend up to `--joint-max` agents (joint mode keeps the dense pairs; the
  sparse structure refuses it);
- `env+shield`: `TransformedEnv(env, CBFShield.for_env(env, mode="decentralized"))`.

Every shield uses `connectivity_edges="mst"` (the critical-edge rule is refused above 64
agents). Times are medians over `--repeats` repeats, interleaved (each repeat steps every
row once, so machine noise hits them alike) after one warm-up step. `us/agent-step` is the
step's time over `B x N`. Peak memory is the resident-set high-water mark of one step above
the step's start (`resource.getrusage(RUSAGE_SELF).ru_maxrss` of a forked child, whose
high-water mark starts at its current size: the step's own working memory, not the
objects built before it), `build MB` the resident size the row's objects added when built.

`--referee` instead rolls shielded swarms (`--referee-sizes`, one env each, `pairs="exact"`)
for `--referee-steps` steps with converging, dispersing (the two halves fly apart) and
obstacle-seeking nominals (and the greedy controller for `--greedy-steps` steps) and judges
the true states with an independent numpy referee (every pair, breadth-first search; the
definitions of `tests/_geometry.py`, vectorised): collisions, obstacle hits,
disconnected steps, speed and input excess. It prints the total, which must be 0.

Writes `--out` (default `benchmarks/results/bench_scale.json`) and the plot of us per
agent-step against `N` beside it (`.png`).
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import pickle
import resource
import statistics
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import TransformedEnv

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_results  # noqa: E402

from safe_coverage.envs import CoverageEnv, make_config  # noqa: E402
from safe_coverage.shield import CBFShield  # noqa: E402

GOALS = {
    "decentralized_one_env_1024_ms": 20.0,
    "cost_ratio_16_to_1024": 2.0,
    "peak_step_mb": 1024.0,
    "env_shield_1024_agent_steps_per_s": 50_000.0,
}


def _scenario(n: int) -> str:
    return "a" if n == 4 else f"swarm{n}"


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def _peak_mb(fn) -> float:
    """The resident high-water mark of `fn()` above its start [MB], in a forked child."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # the child: its high-water mark starts at its current size
        os.close(r)
        try:
            start = _rss_mb()
            fn()
            peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
            out = max(peak - start, 0.0)
        except BaseException as err:  # noqa: BLE001 - reported, never raised in the child
            out = f"{type(err).__name__}: {err}"
        os.write(w, pickle.dumps(out))
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as f:
        data = f.read()
    os.waitpid(pid, 0)
    return pickle.loads(data)


def _random_action(B: int, N: int, dtype, gen) -> torch.Tensor:
    return 4.0 * (torch.rand(B, N, 2, generator=gen, dtype=torch.float64) - 0.5).to(dtype)


class Row:
    """One benchmark row: a `step()` to time, its labels and its measurements."""

    def __init__(self, kind: str, n: int, b: int, step, build_mb: float, extra=None) -> None:
        self.kind, self.n, self.b, self.step, self.build_mb = kind, n, b, step, build_mb
        self.extra = extra or {}
        self.times: list[float] = []
        self.fallbacks = 0
        self.nan = False


def _env_rows(n: int, b: int, args, gen) -> list[Row]:
    cfg = make_config(_scenario(n))
    rows = []
    before = _rss_mb()
    env = CoverageEnv(cfg, num_envs=b, seed=args.seed)
    state = {"td": env.reset()}
    dtype = state["td"]["agents", "position"].dtype
    rows.append(Row("env", n, b, None, _rss_mb() - before))

    def env_step():
        td = state["td"]
        td["agents", "action"] = _random_action(b, n, dtype, gen)
        state["td"] = env.step(td)["next"]
        return None

    rows[-1].step = env_step

    # env + shield
    before = _rss_mb()
    base = CoverageEnv(cfg, num_envs=b, seed=args.seed + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sh_both = CBFShield.for_env(base, mode="decentralized", connectivity_edges="mst")
    tenv = TransformedEnv(base, sh_both)
    built_both = _rss_mb() - before
    es = {}

    def both_step():
        td = es["td"]
        td["agents", "action"] = _random_action(b, n, dtype, gen)
        out = tenv.step(td)
        es["td"] = out["next"]
        return out["next"]

    # the shield alone: states of the shielded rollout (safe), fresh random nominals
    snaps = []
    td = tenv.reset()
    for _ in range(6):
        td["agents", "action"] = _random_action(b, n, dtype, gen)
        td = tenv.step(td)["next"]
        snaps.append(td.clone())
    snaps, es["td"] = snaps[3:], td
    shields = [("decentralized", be) for be in args.backends]
    if n <= args.joint_max:
        shields.append(("joint", "torch"))
    for mode, backend in shields:
        before = _rss_mb()
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sh = CBFShield.for_env(env, mode=mode, backend=backend, connectivity_edges="mst")
        except (ValueError, ImportError) as err:
            print(f"  skip shield {mode} {backend} at N={n}: {err}")
            continue
        built = _rss_mb() - before
        k = {"i": 0}

        def shield_step(sh=sh, k=k):
            s = snaps[k["i"] % len(snaps)]
            k["i"] += 1
            u = _random_action(b, n, dtype, gen)
            x, v = s["agents", "position"], s["agents", "velocity"]
            return sh.filter(u, x, v, s["obstacle_position"] if sh._needs_obstacles else None)

        rows.append(Row(f"shield {mode} {backend}", n, b, shield_step, built, {"pairs": sh.pairs}))

    rows.append(Row("env+shield", n, b, both_step, built_both, {"pairs": sh_both.pairs}))
    return rows


def _record(row: Row, out) -> None:
    if out is None:
        return
    if hasattr(out, "fallback"):  # ShieldOutput
        row.fallbacks += int(out.fallback.sum())
        row.nan |= not bool(torch.isfinite(out.action).all())
    else:  # the env's next tensordict
        row.fallbacks += int(out["shield_fallback"].sum())
        row.nan |= not bool(torch.isfinite(out["agents", "action_safe"]).all())


def run_bench(args) -> list[dict]:
    torch.set_num_threads(args.threads)
    gen = torch.Generator().manual_seed(args.seed)
    rows: list[Row] = []
    for n in args.sizes:
        b = max(args.agents // n, 1)
        rows.extend(_env_rows(n, b, args, gen))
    with torch.no_grad():
        kept = []
        for row in rows:  # warm-up, then the memory of one step (forked)
            try:
                _record(row, row.step())
            except Exception as err:  # noqa: BLE001 - a backend that cannot run this row
                print(f"  skip {row.kind} at N={row.n}: {type(err).__name__}: {err}")
                continue
            row.peak_mb = _peak_mb(row.step) if args.memory else None
            kept.append(row)
        rows = kept
        for _ in range(args.repeats):  # interleaved
            for row in rows:
                t0 = time.perf_counter()
                out = row.step()
                row.times.append(time.perf_counter() - t0)
                _record(row, out)
    results = []
    for row in rows:
        ms = 1e3 * statistics.median(row.times)
        agents = row.n * row.b
        results.append(
            {
                "row": row.kind,
                "scenario": _scenario(row.n),
                "n_agents": row.n,
                "num_envs": row.b,
                "ms_per_step": ms,
                "us_per_agent_step": 1e3 * ms / agents,
                "agent_steps_per_s": agents / (ms / 1e3),
                "peak_step_mb": row.peak_mb,
                "build_mb": row.build_mb,
                "fallbacks": row.fallbacks,
                "nan": row.nan,
                "repeats": len(row.times),
                **row.extra,
            }
        )
        gc.collect()
    return results


# --- the referee ---------------------------------------------------------------------------
def _pair_min(x: np.ndarray) -> float:
    """Smallest distance between two different UAVs of `x [N, 2]`, in row blocks."""
    best = math.inf
    for s in range(0, x.shape[0], 256):
        d = np.sqrt(((x[s : s + 256, None] - x[None]) ** 2).sum(-1))
        d[np.arange(d.shape[0]), np.arange(s, s + d.shape[0])] = np.inf
        best = min(best, float(d.min()))
    return best


def _obstacle_min(x: np.ndarray, obstacles: np.ndarray) -> float:
    o = obstacles[np.isfinite(obstacles).all(-1)]
    if not len(o):
        return math.inf
    return float(
        min(
            np.sqrt(((x[s : s + 256, None] - o[None]) ** 2).sum(-1)).min()
            for s in range(0, x.shape[0], 256)
        )
    )


def _connected(x: np.ndarray, radius: float) -> bool:
    """Breadth-first search on the disc graph `||x_i - x_j|| <= radius` from UAV 0."""
    n = x.shape[0]
    seen = np.zeros(n, dtype=bool)
    seen[0] = True
    frontier = np.array([0])
    while len(frontier):
        d2 = ((x[frontier, None] - x[None]) ** 2).sum(-1)
        new = (d2 <= radius * radius).any(0) & ~seen
        seen |= new
        frontier = np.flatnonzero(new)
    return bool(seen.all())


def _toward(target, x, v, cfg):
    d = target - x
    cmd = cfg.v_max * d / torch.linalg.vector_norm(d, dim=-1, keepdim=True).clamp_min(1e-9)
    u = (cmd - v) / cfg.dt
    return u * (cfg.u_max / torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp_min(cfg.u_max))


def _nominal(name: str, td, cfg, obstacles, controller):
    x, v = td["agents", "position"], td["agents", "velocity"]
    if name == "converging":
        return _toward(x.mean(-2, keepdim=True).expand_as(x), x, v, cfg)
    if name == "dispersing":
        side = torch.where(x[..., :1] < x[..., :1].mean(-2, keepdim=True), -1.0, 1.0)
        return _toward(x + torch.cat([side, torch.zeros_like(side)], -1).to(x.dtype), x, v, cfg)
    if name == "obstacle-seeking":
        o = obstacles.to(x.dtype)
        fin = torch.isfinite(o).all(-1, keepdim=True)
        o = torch.where(fin, o, torch.full_like(o, 1e9))
        near = torch.empty_like(x)
        for s in range(0, x.shape[1], 256):  # nearest obstacle, in blocks
            d2 = (x[:, s : s + 256, None] - o[:, None]).square().sum(-1)
            idx = d2.argmin(-1, keepdim=True).expand(-1, -1, 2)
            near[:, s : s + 256] = o.gather(1, idx)
        return _toward(near, x, v, cfg)
    return controller(td)["agents", "action"]


def run_referee(args) -> list[dict]:
    from safe_coverage.policies import make_controller

    torch.set_num_threads(args.threads)
    rows = []
    for n in args.referee_sizes:
        cfg = make_config(_scenario(n))
        for name in ("converging", "dispersing", "obstacle-seeking", "greedy"):
            steps = args.greedy_steps if name == "greedy" else args.referee_steps
            if steps <= 0:
                continue
            base = CoverageEnv(cfg, num_envs=1, seed=args.seed)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                sh = CBFShield.for_env(
                    base, mode="decentralized", connectivity_edges="mst", pairs="exact"
                )
            env = TransformedEnv(base, sh)
            td = env.reset()
            obstacles = base.get_state()["obstacles"]
            controller = make_controller("greedy", cfg) if name == "greedy" else None
            found = dict.fromkeys(("collision", "obstacle", "disconnected", "speed", "input"), 0)
            fallbacks, nan, worst_pair, worst_obs, t_shield = 0, False, math.inf, math.inf, []
            o_np = obstacles[0].double().numpy()
            t0 = time.perf_counter()
            with torch.no_grad():
                for _ in range(steps):
                    td["agents", "action"] = _nominal(name, td, cfg, obstacles, controller)
                    v0 = td["agents", "velocity"].double()
                    out = env.step(td)["next"]
                    t_shield.append(sh._last_info["time"])
                    u = out["agents", "action_safe"].double()
                    nan |= not bool(torch.isfinite(u).all())
                    fallbacks += int(out["shield_fallback"].sum())
                    x = out["agents", "position"][0].double().numpy()
                    pair, ob = _pair_min(x), _obstacle_min(x, o_np)
                    worst_pair, worst_obs = min(worst_pair, pair), min(worst_obs, ob)
                    found["collision"] += int(pair < 2 * cfg.uav_radius)
                    found["obstacle"] += int(ob < cfg.obstacle_safe_distance)
                    found["disconnected"] += int(not _connected(x, cfg.comm_radius))
                    tol = 1e-9 if x.dtype == np.float64 and base.dtype == torch.float64 else 1e-6
                    speed = torch.linalg.vector_norm(v0 + cfg.dt * u, dim=-1).max()
                    found["speed"] += int(float(speed) > cfg.v_max + tol)
                    found["input"] += int(
                        float(torch.linalg.vector_norm(u, dim=-1).max()) > cfg.u_max + tol
                    )
                    td = out
            row = {
                "n_agents": n,
                "scenario": _scenario(n),
                "nominal": name,
                "steps": steps,
                **found,
                "violations": sum(found.values()),
                "fallbacks": fallbacks,
                "nan": nan,
                "min_pair_distance": worst_pair,
                "min_obstacle_distance": worst_obs,
                "shield_ms_median": 1e3 * statistics.median(t_shield),
                "wall_s": time.perf_counter() - t0,
            }
            rows.append(row)
            print(
                f"| {n} | {name} | {steps} | {found['collision']} | {found['obstacle']} | "
                f"{found['disconnected']} | {found['speed']} | {found['input']} | {fallbacks} | "
                f"{worst_pair:.3f} | {worst_obs:.3f} | {row['shield_ms_median']:.1f} |",
                flush=True,
            )
    return rows


# --- output ----------------------------------------------------------------------------------
def _table(results: list[dict]) -> str:
    lines = [
        "| row | N | B | ms/step | us/agent-step | agent-steps/s | peak MB (step) | fallbacks |",
        "|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in results:
        peak = r["peak_step_mb"]
        peak = f"{peak:.0f}" if isinstance(peak, float) else ("" if peak is None else str(peak))
        lines.append(
            f"| {r['row']} | {r['n_agents']} | {r['num_envs']} | {r['ms_per_step']:.2f} | "
            f"{r['us_per_agent_step']:.1f} | {r['agent_steps_per_s']:,.0f} | {peak} | "
            f"{r['fallbacks']} |"
        )
    return "\n".join(lines)


def _goals(results: list[dict]) -> dict:
    def cell(kind, n):
        return next((r for r in results if r["row"] == kind and r["n_agents"] == n), None)

    out = {}
    one = cell("shield decentralized torch", 1024)
    if one is not None and one["num_envs"] == 1:
        out["decentralized_one_env_1024_ms"] = one["ms_per_step"]
    a, b = cell("shield decentralized torch", 16), cell("shield decentralized torch", 1024)
    if a and b:
        out["cost_ratio_16_to_1024"] = b["us_per_agent_step"] / a["us_per_agent_step"]
    peaks = [r["peak_step_mb"] for r in results if isinstance(r["peak_step_mb"], float)]
    if peaks:
        out["peak_step_mb"] = max(peaks)
    both = cell("env+shield", 1024)
    if both:
        out["env_shield_1024_agent_steps_per_s"] = both["agent_steps_per_s"]
    return out


def _plot(results: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for kind in dict.fromkeys(r["row"] for r in results):
        pts = [(r["n_agents"], r["us_per_agent_step"]) for r in results if r["row"] == kind]
        ax.plot(*zip(*pts), marker="o", label=kind)
    ax.set_xscale("log", base=2)
    ax.set_yscale("log")
    ax.set_xlabel("N UAVs per env (B x N fixed)")
    ax.set_ylabel("us per agent-step")
    ax.set_title("cost per agent-step against the team size")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=[4, 16, 64, 256, 1024])
    p.add_argument("--agents", type=int, default=1024, help="B x N, fixed across sizes")
    p.add_argument(
        "--backends",
        nargs="+",
        default=["torch", "native", "daqp"],
        help="decentralized backends (the torch backend first)",
    )
    p.add_argument("--joint-max", type=int, default=64, help="joint mode up to this N")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument(
        "--no-memory", dest="memory", action="store_false", help="skip the forked peak-memory step"
    )
    p.add_argument(
        "--referee", action="store_true", help="run the referee rollouts instead of the timings"
    )
    p.add_argument("--referee-sizes", type=int, nargs="+", default=[256, 1024])
    p.add_argument("--referee-steps", type=int, default=20)
    p.add_argument("--greedy-steps", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--out",
        default=None,
        help="default benchmarks/results/bench_scale.json (--referee: bench_scale_referee.json)",
    )
    args = p.parse_args(argv)
    argv = sys.argv[1:] if argv is None else argv
    if args.referee:
        print(
            "| N | nominal | steps | collisions | obstacle hits | disconnected | speed | "
            "input | fallbacks | min pair [m] | min obstacle [m] | shield ms |"
        )
        print("|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        rows = run_referee(args)
        total = sum(r["violations"] for r in rows)
        print(f"\nreferee violations: {total}")
        out = args.out or "benchmarks/results/bench_scale_referee.json"
        write_results(out, "bench_scale.py", argv, rows, violations=total)
        return {"rows": rows, "violations": total}
    t0 = time.perf_counter()
    results = run_bench(args)
    print(_table(results))
    goals = _goals(results)
    print("\ngoals:")
    for k, v in goals.items():
        limit = GOALS[k]
        ok = v >= limit if k.endswith("per_s") else v <= limit
        print(
            f"  {k}: {v:,.2f} (target {'>=' if k.endswith('per_s') else '<='} {limit:,.0f}): "
            f"{'met' if ok else 'NOT met'}"
        )
    out = Path(args.out or "benchmarks/results/bench_scale.json")
    write_results(
        out,
        "bench_scale.py",
        argv,
        results,
        goals=goals,
        targets=GOALS,
        wall_s=time.perf_counter() - t0,
        memory="ru_maxrss high-water mark of one step above its start, forked child",
    )
    _plot(results, out.with_suffix(".png"))
    print(f"wrote {out.with_suffix('.png')}")
    return {"rows": results, "goals": goals}


if __name__ == "__main__":
    main()
