"""Deployment: one UAV's policy + decentralized shield, and policy export (Section V-D).

- `UAVController` - the piece a ROS / PX4 bridge calls every control period.
- `AgentActor` - one agent's actor as a plain `nn.Module`.
- `export_actor` / `load_exported_actor` - `torch.export` (or TorchScript)
  files of an actor, with the metadata a bridge needs.
- `local_information` / `local_observation` - what a UAV knows, and its
  observation built by the env's own builder.
- `DecentralizedTeam` - N controllers as a TorchRL policy, for closed-loop tests.
"""

from __future__ import annotations

from .actor import ActorSpec, AgentActor
from .controller import ControlOutput, UAVController
from .export import ExportedActor, export_actor, is_exported_file, load_exported_actor
from .local import LocalInformation, local_information, local_observation, other_agents
from .team import DecentralizedTeam

__all__ = [
    "ActorSpec",
    "AgentActor",
    "ControlOutput",
    "DecentralizedTeam",
    "ExportedActor",
    "LocalInformation",
    "UAVController",
    "export_actor",
    "is_exported_file",
    "load_exported_actor",
    "local_information",
    "local_observation",
    "other_agents",
]
