"""The progress of long work, on a terminal: a bar that appears only once the work has taken a
few seconds, names the stage it is in, and stays off where standard error is no terminal (a
log, a pipe, CI)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

from tqdm import tqdm

# Seconds of work before the bar appears.
DELAY = 3.0


@contextlib.contextmanager
def stages(what: str, count: int) -> Iterator[Callable[[str], None]]:
    """A bar of ``count`` stages named ``what``; the block is given ``step(name)``, called as
    each stage begins."""
    bar = tqdm(total=count, desc=what, unit="stage", delay=DELAY, disable=None, leave=False)
    begun = False

    def step(name: str) -> None:
        nonlocal begun
        if begun:
            bar.update()
        begun = True
        bar.set_postfix_str(name, refresh=False)

    try:
        yield step
    finally:
        bar.close()
