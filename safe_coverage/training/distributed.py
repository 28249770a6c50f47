"""Collection in worker processes: TorchRL's multi-process collectors on one machine and
its Ray collector on a cluster.

`TrainConfig.collector` picks one (the trainer's `make_collector` builds it here):

| value | TorchRL class | where the envs run | a batch |
|---|---|---|---|
| `"async"` | `AsyncCollector` | one local worker | `frames_per_batch` frames of that worker |
| `"multi_sync"` | `MultiSyncCollector` | `num_workers` local workers | `frames_per_batch / num_workers` frames of every worker, concatenated |
| `"multi_async"` | `MultiAsyncCollector` | `num_workers` local workers | `frames_per_batch` frames of the first worker ready |
| `"ray"` | `torchrl.collectors.distributed.RayCollector` (`sync=True`) | `num_workers` Ray actors, on any node of the cluster | `frames_per_batch / num_workers` frames of every actor, concatenated |

Every worker builds the run's env, behind the run's shield (backend and native kernel
included), from the config: `functools.partial(make_worker_env, cfg, seed=s)` with
one torch thread and its own seed `s` (`worker_seeds`). The policy's weights reach the
workers through TorchRL's weight-sync schemes after every round of updates (shared
memory for local workers, `RayWeightSyncScheme` for Ray actors).

Local workers are started with Python's `spawn`: the child re-imports the main script,
so a script that trains with them needs an `if __name__ == "__main__":` guard
(`check_main_guard` refuses to start them otherwise, instead of waiting forever). A
worker that dies stops the run with a `CollectorError` that names it
(`checked_batches`); `--resume` continues from the last checkpoint.
"""

from __future__ import annotations

import ast
import importlib.util
import os
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = [
    "COLLECTORS",
    "RAY_INSTALL",
    "CollectorError",
    "check_main_guard",
    "checked_batches",
    "make_worker_env",
    "push_weights",
    "ray_missing",
    "start_ray",
    "worker_seeds",
]

COLLECTORS = ("sync", "async", "multi_sync", "multi_async", "ray")
"""The accepted values of `TrainConfig.collector`."""

MULTI_WORKER = ("multi_sync", "multi_async", "ray")
"""The collectors that run `TrainConfig.num_workers` workers."""

RAY_INSTALL = 'pip install "safe-coverage[ray]"'
"""How to install the optional Ray dependency."""

WORKER_SEED_STRIDE = 1_000_003
"""Seed distance between two workers (a prime above any run's number of iterations)."""


class CollectorError(RuntimeError):
    """A collector's worker could not start or died; the message says which and what to do."""


def worker_seeds(seed: int, iterations: int, num_workers: int) -> list[int]:
    """The seeds of a collector's workers: worker `i` of a collector built after
    `iterations` batches gets `seed + iterations + i * WORKER_SEED_STRIDE` (its env
    generator and its torch, numpy and Python RNGs). A resumed run so draws new
    layouts and noise, distinct from every worker's."""
    base = seed + iterations
    return [base + i * WORKER_SEED_STRIDE for i in range(num_workers)]


def make_worker_env(cfg: Any, *, seed: int):
    """The env of one collector worker, built in the worker's process: one torch
    thread, the torch / numpy / Python RNGs seeded with `seed`, then
    `make_env(cfg, seed=seed)` (the coverage env behind the run's shield)."""
    from .trainer import _seed_everything, make_env

    torch.set_num_threads(1)
    _seed_everything(seed)
    return make_env(cfg, seed=seed)


# ---------------------------------------------------------------------- the main guard
def _main_statement_line() -> int | None:
    """The line of the `__main__` module's top-level statement that runs now, or `None`
    when no frame of it is on this thread's stack."""
    main = sys.modules.get("__main__")
    frame = sys._getframe(1)
    while frame is not None:
        if frame.f_code.co_name == "<module>" and frame.f_globals is getattr(main, "__dict__", None):
            return frame.f_lineno
        frame = frame.f_back
    return None


def _is_main_test(node: ast.expr) -> bool:
    """`__name__ == "__main__"` (either side)."""
    if not (isinstance(node, ast.Compare) and len(node.ops) == 1
            and isinstance(node.ops[0], ast.Eq)):
        return False
    sides = [node.left, node.comparators[0]]
    names = [s for s in sides if isinstance(s, ast.Name) and s.id == "__name__"]
    consts = [s for s in sides if isinstance(s, ast.Constant) and s.value == "__main__"]
    return len(names) == 1 and len(consts) == 1


def _guarded(tree: ast.Module, line: int) -> bool:
    """Whether `line` lies in the body of an `if __name__ == "__main__":` block."""
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and _is_main_test(node.test):
            body_end = max(getattr(n, "end_lineno", n.lineno) for n in node.body)
            if node.body[0].lineno <= line <= body_end:
                return True
    return False


def _reimported_main_source() -> str | None:
    """The file that a spawned child re-runs as `__mp_main__` (as `multiprocessing.spawn`
    decides), or `None` when it re-runs nothing (an interactive interpreter, `python -c`,
    a package's `__main__.py`)."""
    main = sys.modules.get("__main__")
    if main is None:
        return None
    spec = getattr(main, "__spec__", None)
    name = getattr(spec, "name", None)
    if name is not None:
        if name == "__main__" or name.endswith(".__main__"):
            return None
        return getattr(spec, "origin", None)
    path = getattr(main, "__file__", None)
    if path is None or Path(path).stem == "ipython":
        return None
    return path


def check_main_guard(what: str) -> None:
    """Refuse to spawn local workers from an unguarded main script.

    With the `spawn` (or `forkserver`) start method a worker re-runs the main script
    before it unpickles its task. When the script starts training at its top level,
    the worker starts it again, `multiprocessing` refuses the second spawn and the
    worker exits before it has taken its end of the collector's pipe; that end stays
    open in the parent's `multiprocessing` resource sharer, so the parent's wait for the
    worker never ends. This check finds the top-level statement of `__main__` that is
    running now and raises unless it lies inside an `if __name__ == "__main__":` block.

    Args:
        what: the collector, for the message (`TrainConfig.collector='multi_sync'`).

    Raises:
        CollectorError: the statement is not guarded (the message shows the fix).
    """
    method = torch.multiprocessing.get_start_method(allow_none=True) or "spawn"
    if method == "fork":
        return
    source = _reimported_main_source()
    line = _main_statement_line()
    if source is None or line is None:
        return
    try:
        tree = ast.parse(Path(source).read_text(), filename=source)
    except (OSError, SyntaxError, ValueError):
        return
    if not _guarded(tree, line):
        raise CollectorError(
            f"{what} starts worker processes with {method!r}, which re-run the main script "
            f"{source} (line {line} starts training at its top level): the workers would "
            f"start training again and the run would wait for them forever. Put the "
            f"script's entry point under `if __name__ == \"__main__\":`, or use "
            f"TrainConfig.collector='sync'."
        )


# ---------------------------------------------------------------------- Ray
def ray_missing() -> str | None:
    """`None` when Ray imports, else the reason and how to install it."""
    if importlib.util.find_spec("ray") is None:
        return f"Ray is not installed: {RAY_INSTALL}"
    return None


def start_ray(address: str | None, num_workers: int) -> None:
    """Connect to the Ray cluster at `address`, or start a local one.

    `address=None` starts a single-node cluster with at least `num_workers` CPUs and
    no dashboard, every Ray server bound to the loopback interface (Ray's
    `RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0` setting, the default of its single-machine
    platforms); a string is passed to `ray.init` (`"auto"`: the cluster that
    `ray start` joined this node to; `"HOST:6379"`). A cluster already connected in this
    process is reused.

    Raises:
        CollectorError: the cluster has fewer CPUs than `num_workers` actors need (one
            each), so the actors would wait forever to be scheduled.
    """
    import ray

    if not ray.is_initialized():
        if address is None:
            _init_loopback_ray(num_cpus=max(num_workers, os.cpu_count() or 1))
        else:
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
    cpus = ray.cluster_resources().get("CPU", 0)
    if cpus < num_workers:
        raise CollectorError(
            f"TrainConfig.num_workers={num_workers}: the Ray cluster at "
            f"{address or 'localhost'} has {cpus:g} CPUs, and every collector actor needs "
            f"one; join more nodes (`ray start --address=HEAD:6379`) or lower num_workers"
        )


def _init_loopback_ray(num_cpus: int) -> None:
    """`ray.init` of a local cluster whose servers listen on 127.0.0.1 only."""
    import ray
    from ray._private import ray_constants

    var = ray_constants.ENABLE_RAY_CLUSTERS_ENV_VAR
    saved_env, saved_flag = os.environ.get(var), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[var], ray_constants.ENABLE_RAY_CLUSTER = "0", False  # read by Ray's processes
    try:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 configure_logging=False)
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = saved_flag
        if saved_env is None:
            os.environ.pop(var, None)
        else:
            os.environ[var] = saved_env


# ---------------------------------------------------------------------- worker failures
_RESUME = "`safe-coverage train --resume` continues from the last checkpoint"


def _ray_actor_errors() -> tuple[type[BaseException], ...]:
    if importlib.util.find_spec("ray") is None or "ray" not in sys.modules:
        return ()
    from ray.exceptions import RayActorError, RayTaskError

    return RayActorError, RayTaskError


def _dead_workers(procs) -> list[str]:
    return [f"worker {i} (exit code {p.exitcode})" for i, p in enumerate(procs)
            if not p._closed and not p.is_alive()]


def _raise_if_dead(procs, what: str) -> None:
    dead = _dead_workers(procs)
    if dead:
        raise CollectorError(f"{what}: a collector worker process died ({', '.join(dead)}); "
                             f"{_RESUME}")


def push_weights(collector, what: str) -> None:
    """`collector.update_policy_weights_()`, which cannot wait for a dead worker.

    With local workers TorchRL's shared-memory scheme writes the weights into shared
    memory and waits for every worker's acknowledgement, without a time limit. Dead
    workers are refused before the call, and a watchdog thread answers the wait for a
    worker that dies during it, so the call returns and the run stops with a
    `CollectorError`. A Ray actor that died makes the call raise `RayActorError` (or,
    when the weights go over the gloo group, a `RuntimeError`), which becomes a
    `CollectorError` too.
    """
    procs = getattr(collector, "procs", None)
    if procs is None:  # in-process or Ray
        try:
            collector.update_policy_weights_()
        except _ray_actor_errors() as exc:
            raise CollectorError(f"{what}: a Ray collector actor died or failed ({exc}); "
                                 f"{_RESUME}") from exc
        except RuntimeError as exc:
            if not hasattr(collector, "remote_collectors"):
                raise
            # the weights travel over a torch.distributed (gloo) group: an actor that
            # died closes its end, and the send fails with a RuntimeError
            raise CollectorError(f"{what}: sending the weights to the Ray collector actors "
                                 f"failed, an actor died ({exc}); {_RESUME}") from exc
        return
    _raise_if_dead(procs, what)
    done = threading.Event()
    schemes = getattr(collector, "_weight_sync_schemes", None) or {}
    acks = [getattr(scheme, "_ack_queues", {}) for scheme in schemes.values()]

    def answer_for_the_dead() -> None:
        while not done.wait(0.2):
            dead = [i for i, p in enumerate(procs) if not p._closed and not p.is_alive()]
            for queues in acks:
                for i in dead:
                    if i in queues:
                        queues[i].put("worker died")
            if dead:
                return

    watchdog = threading.Thread(target=answer_for_the_dead, daemon=True)
    watchdog.start()
    try:
        collector.update_policy_weights_()
    finally:
        done.set()
        watchdog.join()
    _raise_if_dead(procs, what)


def checked_batches(collector, what: str) -> Iterator[TensorDictBase]:
    """Iterate `collector`, turning a worker's death into a `CollectorError`.

    TorchRL's multi-process collectors check their workers while they wait for data
    and raise a `RuntimeError` when one has exited; Ray raises `RayActorError` when an
    actor died. Either ends the run with a message that names the collector and says
    how to continue, instead of a wait without end. A stacked batch (`[workers, B, T]`)
    is flattened to `[workers * B, T]`, one row per env.
    """
    ray_errors = _ray_actor_errors()
    it = iter(collector)
    while True:
        try:
            batch = next(it)
        except StopIteration:
            return
        except ray_errors as exc:
            raise CollectorError(f"{what}: a Ray collector actor died or failed ({exc}); "
                                 f"{_RESUME}") from exc
        except RuntimeError as exc:
            if "process failed" not in str(exc) and "failed to initialize" not in str(exc):
                raise
            raise CollectorError(f"{what}: a collector worker process died ({exc}); "
                                 f"{_RESUME}") from exc
        if batch.ndim > 2:
            batch = batch.reshape(-1, batch.shape[-1])
        yield batch

