"""How many intra-op threads a solve or a fit runs on.

A solve's operations are small (a batch of 6x6 systems, 12-number residuals): below a few
hundred targets, a second thread gains nothing, and every parallel region waits for all its
threads, which another program on the same cores delays. Measured on a 2-core machine (the
PUMA, 512 movements, ``scripts/benchmark.py``): quiet, 1 and 100 targets solve as fast on one
thread as on two, 1000 targets 1.26 times faster on two; with another torch program running,
torch's two threads against these defaults were 4.1 times slower at batch 1, 16 at 100, 2.5 at
1000 and 1.8 at 10^4 (and the 512-movement fit 4.0; the README's Speed table). So work on fewer
than ``THREADED_ROWS`` rows runs on one thread, and larger work on torch's threads, as many as
cores are idle (on Linux: the cores less the runnable threads of other programs, from
``/proc``). The ``threads`` setting overrides both.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import torch

# Work on fewer rows (targets, movements) than this runs on one thread.
THREADED_ROWS = 256


def busy_cores() -> int:
    """Threads of other programs that are runnable now (Linux; 0 where ``/proc`` says
    nothing): the system's runnable threads less this process's."""
    try:
        total = int(Path("/proc/loadavg").read_text().split()[3].split("/")[0])
        ours = sum(
            stat.read_text().rsplit(")", 1)[1].split()[0] == "R"
            for stat in Path("/proc/self/task").glob("*/stat")
        )
    except (OSError, ValueError, IndexError):
        return 0
    return max(0, total - ours)


def cores() -> int:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def threads_for(rows: int, setting: int | None = None) -> int:
    """The threads for work on ``rows`` rows: ``setting`` if given; one below
    ``THREADED_ROWS``; else torch's threads, at most the idle cores (at least one)."""
    if setting is not None:
        return setting
    if rows < THREADED_ROWS:
        return 1
    return max(1, min(torch.get_num_threads(), cores() - busy_cores()))


@contextlib.contextmanager
def running_on(count: int) -> Iterator[None]:
    """Run the block on ``count`` intra-op threads, then restore torch's setting."""
    before = torch.get_num_threads()
    if count == before:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)
