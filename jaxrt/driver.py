"""The host side of every batched render (tiles, adaptive rounds, sweeps, beams, fits' renders).

A compiled program is called batch after batch; the host folds each batch's output into its
arrays while the next batch runs (`pipelined`: one call in flight; measured 1.6x at 4 spp over
waiting for each), a progress bar counts the batches, and Ctrl-C (or, under the CLI, SIGTERM:
`jaxrt.signals`) stops the loop keeping every batch already folded in (`HostLoop.interrupted`).
What a batch computes, and how its output is kept, are the caller's.
"""

from __future__ import annotations

import os
import time
from typing import Callable, Iterable

from jaxrt.signals import keep_finished_work, raise_if_pending


class HostLoop:
    """A progress bar (or none), the count of batches done, the interrupt flag and the loop's wall
    time; use as ``with HostLoop(progress, total, unit, desc) as loop: ...``. `step()` counts a
    batch and calls `on_step(done, total)` (tests interrupt through it). Ctrl-C inside the block
    ends it with ``loop.interrupted`` set; `seconds` is the time spent inside."""

    def __init__(self, progress: bool, total: int, unit: str, desc: str,
                 on_step: Callable[[int, int], None] | None = None):
        self.total, self.done, self.on_step = total, 0, on_step
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit=unit, desc=desc, leave=False)
        self.interrupted = False
        self.seconds = 0.0

    def step(self) -> None:
        self.done += 1
        if self.bar is not None:
            self.bar.update(1)
        if self.on_step is not None:
            self.on_step(self.done, self.total)

    def restart(self, total: int, desc: str) -> None:
        """A new stage (an adaptive round) of `total` batches: counted from 0, without `on_step`."""
        self.total, self.done, self.on_step = total, 0, None
        if self.bar is not None:
            self.bar.reset(total=total)
            self.bar.set_description(desc)

    def __enter__(self) -> HostLoop:
        keep_finished_work()  # under the CLI, a signal now stops at the next batch (jaxrt.signals)
        self._start = time.perf_counter()
        return self

    def __exit__(self, kind, value, traceback) -> bool:
        self.seconds = time.perf_counter() - self._start
        if self.bar is not None:
            self.bar.close()
        if kind is not None and issubclass(kind, KeyboardInterrupt):  # Ctrl-C, or a signal the CLI noted
            self.interrupted = True
            return True  # the finished batches are kept; the one in flight is dropped
        return False


def pipelined(items: Iterable, dispatch: Callable, fold: Callable, on_folded: Callable[[], None] | None = None) -> None:
    """For each item: `dispatch(item)` starts its batch (JAX dispatches asynchronously); then the
    previous item's `fold(item, output)` runs on the host while this one computes. `on_folded()`
    follows each fold (progress, callbacks). A signal the CLI noted (`jaxrt.signals`) stops the
    loop before the next dispatch, the batch in flight dropped."""
    pending = None
    for item in items:
        raise_if_pending()
        out = dispatch(item)
        if pending is not None:
            fold(*pending)
            if on_folded is not None:
                on_folded()
        pending = (item, out)
    if pending is not None:
        fold(*pending)
        if on_folded is not None:
            on_folded()


# Host memory of a tiled render per pixel: float64 sums and squared sums, the float32 last pass and
# counts (68 B), the image, variance and sample-count outputs, and the EXR's channel copies.
# Measured 2026-12-20 as the growth of peak RSS from a 1024x1024 to a 2048x2048 render (1 spp,
# scenes/quad_point_light.toml, `jaxrt render`): 98 B per pixel once the final statistics were
# computed a block at a time (191 B before; an 8K image, 33 Mpx, now needs about 3.3 GB).
HOST_BYTES_PER_PIXEL = 120


def available_memory_bytes() -> int | None:
    """MemAvailable from /proc/meminfo (Linux), else the physical memory, else None (unknown)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (ValueError, OSError, AttributeError):
        return None


def memory_shortfall(need: int, available: int | None = None) -> int | None:
    """The memory available (`available`, else `available_memory_bytes()`) when `need` bytes
    exceed it; None when they fit or the memory is unknown. The host, image, program and build
    estimates all refuse through this."""
    available = available_memory_bytes() if available is None else available
    return available if available is not None and need > available else None


def gb(n: float) -> str:
    return f"{n / 1e9:,.1f} GB"


def check_host_memory(width: int, height: int, what: str, available: int | None = None) -> None:
    """Refuse, before any work, an image whose host arrays alone would not fit in memory: one line
    with the estimate and the limit (a 100000 x 100000 render used to fail with a MemoryError
    after minutes of work)."""
    from jaxrt.errors import JaxrtError

    need = width * height * HOST_BYTES_PER_PIXEL
    available = memory_shortfall(need, available)
    if available is not None:
        raise JaxrtError(f"{what}: a {width}x{height} image needs about {gb(need)} of host memory "
                         f"({HOST_BYTES_PER_PIXEL} B per pixel); {gb(available)} is available")
