"""Put the CBF shield in front of the coverage env and fly random actions safely.

``CBFShield.for_env(env, mode="joint")`` builds the paper's shield (collision,
connectivity on critical edges, speed and acceleration bounds, obstacles when the
scenario has them) from ``env.config``. As a TorchRL transform it filters the action
in the inverse direction: the rollout keeps the policy's nominal action at
``("agents", "action")`` and adds what the env executed and how much the shield
changed it under ``"next"``.

Uniformly random accelerations are the hardest nominal policy there is: without the
shield the team collides and disconnects within a few steps. This script runs the same
random rollout with and without the shield and asserts that the shielded one is
collision-free and connected at every step, then plots the corrections.

Run ``python examples/shield_on_env.py`` (``--smoke`` for the small CI budget).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from torchrl.envs import TransformedEnv  # noqa: E402

from safe_coverage.envs import CoverageEnv  # noqa: E402
from safe_coverage.shield import CBFShield  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
parser.add_argument("--smoke", action="store_true", help="small budget (CI)")
parser.add_argument("--out", default="out/img",
                    help="folder for the picture (default out/img; the pages show docs/img)")
parser.add_argument("--scenario", default="c", help="coverage scenario (c has obstacles)")
args = parser.parse_args()
smoke = args.smoke or os.environ.get("SAFE_COVERAGE_SMOKE") == "1"
num_envs, steps = (16, 30) if smoke else (128, 80)
torch.set_num_threads(1)

# --- the shielded env --------------------------------------------------------------------
base = CoverageEnv(scenario=args.scenario, num_envs=num_envs, seed=0)
shield = CBFShield.for_env(base, mode="joint", backend="daqp")
env = TransformedEnv(base, shield)
print(shield)

# random actions: rollout() without a policy samples the action spec, a box [-u_max, u_max]^2
torch.manual_seed(0)
with torch.no_grad():
    td = env.rollout(steps, break_when_any_done=False)
print("nominal action   ", tuple(td["agents", "action"].shape))
print("executed action  ", tuple(td["next", "agents", "action_safe"].shape))
print("correction norm  ", tuple(td["next", "agents", "shield_correction"].shape))
print("fallback flag    ", tuple(td["next", "shield_fallback"].shape))

# --- the same random actions without the shield ---------------------------------------------
plain = CoverageEnv(scenario=args.scenario, num_envs=num_envs, seed=0)
nominal = td["agents", "action"]  # [B, T, N, 2]


replay_step = iter(range(steps))


def replay(td):
    """Replay the shielded run's nominal actions, step by step."""
    return td.set(("agents", "action"), nominal[:, next(replay_step)])


with torch.no_grad():
    td_plain = plain.rollout(steps, replay, break_when_any_done=False)

collided = td["next", "collision"].squeeze(-1)  # [B, T] on the true positions
connected = td["next", "connected"].squeeze(-1)
correction = td["next", "agents", "shield_correction"].squeeze(-1)  # [B, T, N]
intervened = td["next", "agents", "shield_intervened"].float().mean().item()
fallback = td["next", "shield_fallback"].float().mean().item()
print(f"\n{num_envs} envs x {steps} steps of random actions, scenario ({args.scenario}):")
print(
    f"  without shield: collision on {td_plain['next', 'collision'].float().mean().item():.3f} "
    f"of steps, connected on {td_plain['next', 'connected'].float().mean().item():.3f}"
)
print(
    f"  with shield:    collision on {collided.float().mean().item():.3f} of steps, "
    f"connected on {connected.float().mean().item():.3f}"
)
print(
    f"  the shield changed {intervened:.3f} of the agent-actions (mean correction "
    f"{correction.mean().item():.3f} m/s^2); certificate fallback on {fallback:.3f} of env-steps"
)

# --- the claims ----------------------------------------------------------------------------
assert not collided.any(), "a collision behind the shield"
assert connected.all(), "the team disconnected behind the shield"
assert torch.isfinite(td["next", "agents", "action_safe"]).all()
assert td_plain["next", "collision"].any() or not td_plain["next", "connected"].all(), (
    "random actions should be unsafe without the shield (otherwise this test proves nothing)"
)
u_safe = td["next", "agents", "action_safe"]
assert torch.allclose((u_safe - nominal).norm(dim=-1), correction, atol=1e-5)

# --- pictures: where and how much the shield corrects ---------------------------------------
out = Path(args.out)
out.mkdir(parents=True, exist_ok=True)
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.8))
ax0.hist(correction.flatten().numpy(), bins=40, color="tab:blue")
ax0.set_yscale("log")
ax0.set_xlabel("||u_safe - u_nominal|| [m/s^2]")
ax0.set_ylabel("agent-steps")
ax0.set_title("corrections, random nominal actions")
t = torch.arange(1, steps + 1)
ax1.plot(t, correction.mean((0, 2)).numpy(), label="mean correction [m/s^2]")
ax1.plot(
    t,
    (correction > shield.intervention_tol).float().mean((0, 2)).numpy(),
    label="fraction of agents corrected",
)
ax1.plot(t, td["next", "shield_fallback"].float().mean((0, 2)).numpy(), label="fallback rate")
ax1.set_xlabel("step")
ax1.legend(fontsize=8)
ax1.set_title(f"per step, {num_envs} envs")
fig.tight_layout()
fig.savefig(out / "shield_corrections.png", dpi=100)
print(f"wrote {out / 'shield_corrections.png'}")
