"""Renders and sweeps across processes (`jax.distributed`): every process compiles the same
program for its own devices, takes its share of the host calls, and process 0 gathers the
results and writes the outputs.

A group is named by a coordinator address (HOST:PORT, where process 0 listens), the number of
processes and this process's index: the CLI's ``--coordinator``, ``--num-processes`` and
``--process-id``, or the environment variables ``JAXRT_COORDINATOR``, ``JAXRT_NUM_PROCESSES``
and ``JAXRT_PROCESS_ID`` (so a launcher such as a SLURM job array can start them; under
``srun`` ``SLURM_NTASKS`` and ``SLURM_PROCID`` fill the last two).

The same bits as one process: a host call computes whole batches of pixels (or variants), each
by exactly one process, and the accumulators are gathered as raw bits and summed in process
order, which adds only zeros to every pixel of the first pass. (An adaptive round can split one
pixel's passes between processes; their float64 sum is then exact unless the passes differ by
more than 2^29 in magnitude.)

Collectives run over gloo on the CPU. A process that dies makes JAX's coordination service end
the others after `HEARTBEAT_SECONDS`, with a C++ abort that Python cannot catch, so the CLI
runs each process's work in a child and reports the child's end in one line
(`jaxrt.cli`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from jaxrt.errors import JaxrtError

JOINED_FILE = "JAXRT_JOINED_FILE"  # set by the CLI's supervisor: a file this process makes once the group assembled
JOIN_SECONDS = 60  # how long a process waits for the whole group to join
HEARTBEAT_SECONDS = 10  # how long a silent peer is waited for before the group is ended


@dataclass(frozen=True)
class ProcessGroup:
    coordinator: str  # HOST:PORT of process 0
    count: int
    index: int

    @property
    def is_main(self) -> bool:
        return self.index == 0

    def share(self, n: int) -> np.ndarray:
        """The indices of `n` items (host calls) this process computes: every count-th from its index."""
        return np.arange(self.index, n, self.count)


_joined: ProcessGroup | None = None
# this process's collectives so far: waiting for the group at each gather, and the gathers themselves
timings = {"wait_seconds": 0.0, "gather_seconds": 0.0, "gathers": 0}


def current() -> ProcessGroup | None:
    """The group this process joined (None: it runs alone)."""
    return _joined


def group_from(coordinator: str | None, count: int | None, index: int | None, environ=os.environ) -> ProcessGroup | None:
    """The group the arguments (else the environment) name, validated; None when none is named."""
    coordinator = coordinator or environ.get("JAXRT_COORDINATOR")
    if count is None:
        count = _env_int(environ, "JAXRT_NUM_PROCESSES", "SLURM_NTASKS")
    if index is None:
        index = _env_int(environ, "JAXRT_PROCESS_ID", "SLURM_PROCID")
    if coordinator is None and count in (None, 1) and index in (None, 0):
        return None
    if coordinator is None:
        raise JaxrtError("--coordinator (or JAXRT_COORDINATOR): a process group needs the HOST:PORT of process 0")
    host, _, port = coordinator.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise JaxrtError(f"--coordinator: expected HOST:PORT (a port in 1..65535), got {coordinator!r}")
    if count is None or count < 1:
        raise JaxrtError(f"--num-processes (or JAXRT_NUM_PROCESSES): expected an integer >= 1, got {count}")
    if index is None or not 0 <= index < count:
        raise JaxrtError(f"--process-id (or JAXRT_PROCESS_ID): expected an integer in [0, {count}), got {index}")
    return ProcessGroup(coordinator, count, index)


def _env_int(environ, *names) -> int | None:
    for name in names:
        if name in environ:
            try:
                return int(environ[name])
            except ValueError:
                raise JaxrtError(f"environment variable {name}: expected an integer, got {environ[name]!r}") from None
    return None


def join(group: ProcessGroup, join_seconds: int = JOIN_SECONDS, heartbeat_seconds: int = HEARTBEAT_SECONDS) -> None:
    """Join `group` before JAX's first computation (collectives over gloo). A group that does not
    assemble within `join_seconds` is a JaxrtError naming the coordinator."""
    global _joined
    import jax

    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    try:
        jax.distributed.initialize(group.coordinator, group.count, group.index, initialization_timeout=join_seconds,
                                   heartbeat_timeout_seconds=heartbeat_seconds)
    except Exception as e:  # JAX raises its runtime's errors (DEADLINE_EXCEEDED, UNAVAILABLE) as XlaRuntimeError
        raise JaxrtError(f"process {group.index} of {group.count}: the group did not assemble at "
                         f"{group.coordinator} within {join_seconds} s ({str(e).splitlines()[0][:200]})") from None
    _joined = group
    if os.environ.get(JOINED_FILE):
        open(os.environ[JOINED_FILE], "w").close()


def sum_over_processes(*arrays: np.ndarray) -> list[np.ndarray]:
    """Each host array summed over the group's processes, in process order (raw bits travel: JAX
    without x64 would round float64 and int64 to 32 bits)."""
    group = current()
    if group is None or group.count == 1:
        return list(arrays)
    import time

    from jax.experimental import multihost_utils

    views = [np.ascontiguousarray(a).view(np.uint32) for a in arrays]
    start = time.perf_counter()
    multihost_utils.sync_global_devices("jaxrt: gather")  # the wait for the slowest member, timed apart
    waited = time.perf_counter()
    gathered = multihost_utils.process_allgather(views, tiled=False)  # each (count, *shape)
    timings["wait_seconds"] += waited - start
    timings["gather_seconds"] += time.perf_counter() - waited
    timings["gathers"] += 1
    out = []
    for a, g in zip(arrays, gathered):
        parts = np.asarray(g).view(a.dtype)  # (count, *shape) in the original dtype
        total = parts[0].copy()
        for p in parts[1:]:
            total += p
        out.append(total.reshape(a.shape))
    return out


def group_stop(codes: np.ndarray) -> int:
    """The group's stop from every process's `stop_slots` (summed over the group):
    the first process's nonzero code, adopted here so that this process exits with it too."""
    from jaxrt import signals

    stopped = [int(c) for c in codes if c]
    if stopped:
        signals.adopt(stopped[0] - 128)
    return stopped[0] if stopped else 0


def stop_slots(interrupted: bool) -> np.ndarray:
    """This process's slot of the group's stop codes, to be summed over the group: 0, or the exit
    code its interrupt asks for (130 / 143)."""
    from jaxrt import signals

    slots = np.zeros(current().count, np.int64)
    slots[current().index] = signals.exit_code() if interrupted else 0
    return slots
