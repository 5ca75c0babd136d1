"""Several processes training one run: JAX's multi-controller runtime (`jax.distributed`).

One process per host (or per GPU) runs the same `python -m rsajax.train` command with
its own `--process-id`; `initialize` connects them through a coordinator, after which
`jax.devices()` lists every process's devices and the trainer's env mesh (`n_devices: 0`)
spans them all. The jitted trainer is the same program on every process: params and
metrics come out replicated, the env-batched state split over the processes' devices.

What the driver does differently (rsajax.train): process 0 alone writes the run folder
(config, metrics, TensorBoard events, checkpoints, copilot files); a checkpoint gathers
the env-split state from every process first (`gather`, a collective every process
calls), and a resume reads the checkpoint on every process, so the run folder must be
on a file system they all see. A stop (SIGINT) on any process stops all of them after the
same chunk (`any_process`). When a process dies, the others' next collective fails; the
driver turns that into `PeerLost`, naming the last good checkpoint.

On CPU backends the processes talk through gloo (JAX's CPU collectives), which is how the
tests run two processes on one machine.
"""

from __future__ import annotations

import os
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils

__all__ = [
    "PeerLost",
    "initialize",
    "is_initialized",
    "process_count",
    "process_index",
    "is_main",
    "gather",
    "any_process",
    "ENV_VARS",
]

# read when the command line gives none (e.g. set by a launcher script per process)
ENV_VARS = ("RSAJAX_COORDINATOR", "RSAJAX_NUM_PROCESSES", "RSAJAX_PROCESS_ID")


class PeerLost(RuntimeError):
    """Another process of the run stopped answering (it died, or its host went away)."""


_INITIALIZED = False


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    auto: bool = False,
    heartbeat_timeout_s: int = 100,
) -> bool:
    """Connect this process to the others of its run; True when it did.

    `coordinator` ("host:port" of process 0), `num_processes` and `process_id` come from
    the arguments or, where those are None, from RSAJAX_COORDINATOR, RSAJAX_NUM_PROCESSES
    and RSAJAX_PROCESS_ID. With none of them and `auto`, JAX detects the cluster itself
    (SLURM, Open MPI, Kubernetes; `jax.distributed.initialize()` without arguments).
    With none and not `auto` nothing happens (a single-process run). Must run before
    anything else touches JAX's devices."""
    global _INITIALIZED

    env = [os.environ.get(k) for k in ENV_VARS]
    coordinator = coordinator if coordinator is not None else env[0]
    if num_processes is None and env[1]:
        num_processes = int(env[1])
    if process_id is None and env[2]:
        process_id = int(env[2])
    given = [coordinator, num_processes, process_id]
    if all(v is None for v in given) and not auto:
        return False
    if any(v is None for v in given) and not auto:
        raise ValueError(
            "--coordinator, --num-processes and --process-id go together (or set "
            f"{', '.join(ENV_VARS)}); got coordinator={coordinator!r}, "
            f"num_processes={num_processes!r}, process_id={process_id!r}"
        )
    # CPU processes need a collectives library to all-reduce between them; the setting is
    # ignored by GPU and TPU clients
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    jax.distributed.initialize(
        coordinator_address=coordinator,
        num_processes=num_processes,
        process_id=process_id,
        heartbeat_timeout_seconds=int(heartbeat_timeout_s),
    )
    _INITIALIZED = True
    return True


def is_initialized() -> bool:
    return _INITIALIZED


def process_count() -> int:

    return jax.process_count()


def process_index() -> int:

    return jax.process_index()


def is_main() -> bool:
    """True on process 0 (the one that writes the run folder); always True alone."""
    return process_index() == 0


def gather(tree: Any) -> Any:
    """Every leaf as a host numpy array of its global value. A leaf split over several
    processes is all-gathered (a collective: every process must call this at the same
    point); a replicated or local one is copied. Alone, the same as `jax.device_get`."""

    def one(x):
        if isinstance(x, jax.Array) and not (x.is_fully_addressable or x.is_fully_replicated):
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(x)

    return jax.tree.map(one, tree)


def any_process(flag: bool) -> bool:
    """True on every process when `flag` is true on any (a collective when several)."""
    if process_count() == 1:
        return bool(flag)

    flags = multihost_utils.process_allgather(np.asarray([bool(flag)], np.int32))
    return bool(np.any(flags))
