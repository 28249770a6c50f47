"""Export one agent's actor to a file a deployment loads without TorchRL.

The exported function is `AgentActor.forward`:

======================  ================  ==================================================
argument / result       shape, dtype      meaning
======================  ================  ==================================================
`observation`         `[B, obs_dim]`  the UAV's observation, layout of
                        float32           `ObservationLayout`
                                          (build it with `local_observation`)
`velocity`            `[B, 2]`        its current velocity v_i [m/s] (used by the
                        float32           velocity head; ignored by an acceleration actor)
result                  `[B, 2]`        the nominal acceleration u_i [m/s^2], *before*
                        float32           the shield
======================  ================  ==================================================

`B` is dynamic (1 to 4096) in a `torch.export` file. The file also stores
`safe_coverage.json`: the `ActorSpec`, the env config (every radius and
bound the shield needs), the observation layout (slice per part) and this table.
"""

from __future__ import annotations

import json
import warnings
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from ..envs.config import CoverageConfig
from ..envs.observation import ObservationLayout
from .actor import ActorSpec, AgentActor

__all__ = [
    "export_actor",
    "load_exported_actor",
    "is_exported_file",
    "ExportedActor",
    "FORMATS",
    "METADATA_FILE",
]

FORMATS = ("export", "torchscript")
METADATA_FILE = "safe_coverage.json"
METADATA_VERSION = 1
MAX_BATCH = 4096

SIGNATURE = {
    "inputs": {
        "observation": "[B, obs_dim] float32: the UAV's observation (ObservationLayout)",
        "velocity": "[B, 2] float32: the UAV's velocity v_i [m/s]",
    },
    "outputs": {
        "acceleration": "[B, 2] float32: the nominal acceleration u_i [m/s^2] (unshielded)"
    },
}


def _metadata(
    actor: AgentActor,
    config: CoverageConfig | None,
    fmt: str,
    shield_options: dict[str, Any] | None = None,
) -> dict[str, Any]:
    meta: dict[str, Any] = {
        "version": METADATA_VERSION,
        "format": fmt,
        "actor": actor.spec.to_dict(),
        "signature": SIGNATURE,
        "max_batch": MAX_BATCH if fmt == "export" else None,
        "dtype": str(next(actor.parameters()).dtype).removeprefix("torch."),
    }
    if config is not None:
        layout = ObservationLayout.from_config(config)
        meta["config"] = config.to_dict()
        meta["layout"] = {k: [s.start, s.stop] for k, s in layout.slices.items()}
    if shield_options:
        meta["shield_options"] = dict(shield_options)
    return meta


def export_actor(
    actor: AgentActor,
    path: str | Path,
    *,
    config: CoverageConfig | None = None,
    shield_options: dict[str, Any] | None = None,
    format: str = "export",
    verify: bool = True,
) -> Path:
    """Write `actor` to `path` with `torch.export` (`.pt2`) or TorchScript.

    Args:
        actor: the `AgentActor` (e.g. `AgentActor.from_policy(policy, i)`).
        path: the output file.

    Keyword Args:
        config: the env config, stored as metadata (needed to build a
            `UAVController` from the file alone).
        shield_options: the `CBFShield.for_env` keywords the policy was trained with
            (a run's `TrainConfig.shield_options`), stored so that the controller
            builds the same shield from the file alone.
        format: `"export"` (`torch.export.export` with a dynamic batch dimension,
            `torch.export.save`) or `"torchscript"` (`torch.jit.trace`, the
            fallback for runtimes without `torch.export`).
        verify: reload the file and check it reproduces the actor on random inputs
            (batch 1 and 7); raises `RuntimeError` if not (max difference > 1e-6).

    Returns:
        `path`.

    Examples:
        >>> actor = AgentActor.from_policy(trained.policy, agent=0)  # doctest: +SKIP
        >>> export_actor(actor, "uav0.pt2", config=cfg)  # doctest: +SKIP
        >>> loaded = load_exported_actor("uav0.pt2")  # doctest: +SKIP
        >>> loaded(torch.zeros(1, loaded.spec.obs_dim), torch.zeros(1, 2)).shape  # doctest: +SKIP
        torch.Size([1, 2])
    """
    if format not in FORMATS:
        raise ValueError(f"export_actor(format={format!r}); accepted values: {list(FORMATS)}")
    if not isinstance(actor, AgentActor):
        raise TypeError(f"export_actor: expected an AgentActor, got {type(actor).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    actor = actor.eval()
    dtype = next(actor.parameters()).dtype
    dev = next(actor.parameters()).device
    obs = torch.zeros(2, actor.spec.obs_dim, dtype=dtype, device=dev)
    vel = torch.zeros(2, 2, dtype=dtype, device=dev)
    meta = json.dumps(_metadata(actor, config, format, shield_options), indent=1)
    with torch.no_grad():
        if format == "export":
            from torch.export import Dim

            batch = Dim("batch", min=1, max=MAX_BATCH)
            program = torch.export.export(
                actor,
                (obs, vel),
                dynamic_shapes={"observation": {0: batch}, "velocity": {0: batch}},
            )
            torch.export.save(program, path, extra_files={METADATA_FILE: meta})
        else:
            with warnings.catch_warnings():  # torch.jit is deprecated in torch 2.13: the fallback
                warnings.filterwarnings("ignore", message=".*deprecated.*")
                traced = torch.jit.trace(actor, (obs, vel))
                torch.jit.save(traced, str(path), _extra_files={METADATA_FILE: meta})
    if verify:
        loaded = load_exported_actor(path)
        gen = torch.Generator(device="cpu").manual_seed(0)
        for b in (1, 7):
            o = torch.randn(b, actor.spec.obs_dim, generator=gen, dtype=dtype).to(dev)
            v = (0.5 * torch.randn(b, 2, generator=gen, dtype=dtype)).to(dev)
            with torch.no_grad():
                err = float((loaded(o, v) - actor(o, v)).abs().max())
            if not err <= 1e-6:
                raise RuntimeError(
                    f"export_actor: the reloaded {format} file {path} differs from the actor by {err:g}"
                )
    return path


@dataclass
class ExportedActor:
    """An actor loaded from an exported file; call it like `AgentActor.forward`.

    Attributes:
        module: the loaded callable (`ExportedProgram.module()` or a ScriptModule).
        spec: the `ActorSpec` stored with it.
        metadata: the stored metadata (`format`, `signature`, `config`, `layout`).
        path: the file.
    """

    module: Any
    spec: ActorSpec
    metadata: dict[str, Any]
    path: Path

    def __call__(self, observation: Tensor, velocity: Tensor) -> Tensor:
        with torch.no_grad():
            return self.module(observation, velocity)

    @property
    def format(self) -> str:
        return self.metadata["format"]

    @property
    def dtype(self) -> torch.dtype:
        return getattr(torch, self.metadata.get("dtype", "float32"))

    def config(self) -> CoverageConfig:
        """The env config stored with the actor (`KeyError` if it was exported without)."""
        if "config" not in self.metadata:
            raise KeyError(f"{self.path}: exported without config=...; pass the config explicitly")
        d = dict(self.metadata["config"])
        for name in ("spawn_center", "obstacle_positions"):
            if d.get(name) is not None:
                d[name] = tuple(tuple(p) if isinstance(p, list) else p for p in d[name])
        return CoverageConfig(**d)


def is_exported_file(path: str | Path) -> bool:
    """`True` if `path` is a zip archive holding `export_actor`'s metadata."""
    try:
        with zipfile.ZipFile(path) as archive:
            return any(n.endswith(f"/extra/{METADATA_FILE}") for n in archive.namelist())
    except (zipfile.BadZipFile, OSError):
        return False


def load_exported_actor(path: str | Path) -> ExportedActor:
    """Load a file written by `export_actor` (either format, detected).

    Raises:
        FileNotFoundError: no such file.
        ValueError: the file is neither a `torch.export` nor a TorchScript file of
            `export_actor`.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"load_exported_actor: {path} does not exist")
    try:
        with zipfile.ZipFile(path) as archive:
            names = archive.namelist()
    except (zipfile.BadZipFile, OSError) as exc:
        raise ValueError(
            f"load_exported_actor: {path} is not an export_actor file ({exc})"
        ) from exc
    # a TorchScript archive holds <name>/data.pkl and <name>/code/; a torch.export one does not
    script = any(n.endswith("/data.pkl") for n in names) and any("/code/" in n for n in names)
    extra = {METADATA_FILE: ""}
    try:
        if script:
            with warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*deprecated.*")
                module = torch.jit.load(str(path), _extra_files=extra)
        else:
            module = torch.export.load(path, extra_files=extra).module()
    except Exception as exc:
        kind = "TorchScript" if script else "torch.export"
        raise ValueError(
            f"load_exported_actor: {path} could not be loaded as a {kind} file: {type(exc).__name__}: {exc}"
        ) from exc
    if not extra[METADATA_FILE]:
        raise ValueError(
            f"load_exported_actor: {path} is not an export_actor file (no {METADATA_FILE} inside)"
        )
    meta = json.loads(extra[METADATA_FILE])
    return ExportedActor(module=module, spec=ActorSpec(**meta["actor"]), metadata=meta, path=path)
