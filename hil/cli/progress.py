"""A bar of the periods done, with an ETA, for the commands that simulate or replay a run.

On a terminal only (stderr; hidden otherwise, so ``--json`` output and pipes see nothing of
it); the work reports through ``progress(periods_done, periods)`` (:func:`period_bar`).
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Callable, Iterator

__all__ = ["period_bar"]


@contextlib.contextmanager
def period_bar(desc: str) -> Iterator[Callable[[int, int], None] | None]:
    """Yield a ``progress(done, total)`` that draws the bar, or None when stderr is not a
    terminal (the work then reports to nobody)."""
    if not sys.stderr.isatty():
        yield None
        return
    from tqdm import tqdm

    with tqdm(unit="period", desc=desc, file=sys.stderr, leave=False) as bar:
        def progress(done: int, total: int) -> None:
            if bar.total != total:
                bar.total = total
            bar.update(done - bar.n)

        yield progress
