"""Compare every QP backend on the shield's own problems.

The shield solves one small projection QP per env (``mode="joint"``, ``2N`` inputs) or
per agent (``mode="decentralized"``, 2 inputs) at every step:

    min_u ||u - u_nominal||^2   s.t.   G u <= h.

``CBFShield.build_qp`` returns exactly that batch (a ``QPProblem``) for a set of states
and nominal actions, without solving anything. This script collects states from a
shielded random-action rollout of scenario (c) (obstacles included), draws fresh random
nominal actions, builds both kinds of QP batches, solves them with every backend in
``available_backends()`` and prints the time and the disagreement with a tight DAQP
reference (``primal_tol = dual_tol = 1e-12``). It asserts that every backend solves
every problem and agrees with the reference.

Run ``python examples/compare_backends.py`` (``--smoke`` for the small CI budget).
"""

from __future__ import annotations

import argparse
import os

import torch
from torchrl.envs import TransformedEnv

from safe_coverage.envs import CoverageEnv
from safe_coverage.shield import CBFShield
from safe_coverage.shield.backends import available_backends, get_backend, unavailable_backends

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--tol", type=float, default=1e-6, help="agreement tolerance on x")
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
num_envs = 16 if smoke else 128
torch.set_num_threads(1)

# --- states the shield actually sees: a shielded rollout with random actions ----------------
base = CoverageEnv(scenario="c", num_envs=num_envs, seed=0)
torch.manual_seed(0)
with torch.no_grad():
    td = TransformedEnv(base, CBFShield.for_env(base, backend="daqp")).rollout(
        20, break_when_any_done=False
    )
state = td[:, -1]["next"]  # the states after 20 steps
x, v = state["agents", "position"], state["agents", "velocity"]
obstacles = state["obstacle_position"]
u_max = base.config.u_max
u_nominal = (2 * torch.rand(x.shape) - 1) * u_max  # fresh random nominals

problems = {
    mode: CBFShield.for_env(base, mode=mode, backend="daqp").build_qp(u_nominal, x, v, obstacles)
    for mode in ("joint", "decentralized")
}
for mode, qp in problems.items():
    print(
        f"{mode:13s} {qp.batch_size:5d} QPs, n = {qp.n_vars}, "
        f"m = {qp.n_constraints} rows ({int(qp.mask.sum(-1).max())} active at most), {qp.dtype}"
    )

# --- solve with every backend ---------------------------------------------------------------
reference = get_backend("daqp", primal_tol=1e-12, dual_tol=1e-12)
names = available_backends()
print(f"\nbackends: {names}")
for name, why in unavailable_backends().items():
    print(f"  not available: {name} ({why})")

rows = []
for mode, qp in problems.items():
    ref = reference.solve(qp)
    assert ref.solved.all(), "the reference must solve every shield QP (they are feasible)"
    for name in names:
        backend = get_backend(name)
        backend.solve(qp[:2])  # warm-up (imports, caches)
        sol = backend.solve(qp)
        err = (sol.x - ref.x).abs().amax(-1)  # [B]
        rows.append(
            {
                "mode": mode,
                "backend": name,
                "ms": 1e3 * sol.solve_time,
                "us_per_qp": 1e6 * sol.solve_time / qp.batch_size,
                "unsolved": int((~sol.solved).sum()),
                "max_err": err.max().item(),
                "max_viol": sol.primal_residual.max().item(),
                "obj_gap": (qp.objective(sol.x) - qp.objective(ref.x)).abs().max().item(),
            }
        )

print(
    f"\n{'mode':13s} {'backend':13s} {'batch ms':>9s} {'us/QP':>8s} {'unsolved':>8s} "
    f"{'max |x - x_ref|':>15s} {'max viol.':>10s} {'|obj gap|':>10s}"
)
for r in rows:
    print(
        f"{r['mode']:13s} {r['backend']:13s} {r['ms']:9.2f} {r['us_per_qp']:8.1f} "
        f"{r['unsolved']:8d} {r['max_err']:15.1e} {r['max_viol']:10.1e} {r['obj_gap']:10.1e}"
    )

# --- the claim: every backend solves every problem and agrees with the reference ------------
for r in rows:
    assert r["unsolved"] == 0, f"{r['backend']} ({r['mode']}) left {r['unsolved']} QPs unsolved"
    assert r["max_err"] <= args.tol, f"{r['backend']} ({r['mode']}) is {r['max_err']:.1e} off"
print(
    f"\nall {len(names)} backends agree with DAQP within {args.tol:g} on "
    f"{sum(qp.batch_size for qp in problems.values())} shield QPs"
)
