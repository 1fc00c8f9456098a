"""One progress display for long commands (rich on a terminal, silent otherwise)."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


class ProgressBar:
    """A rich progress bar fed by ``update(done, total)`` callbacks; silent when stderr is not a terminal."""

    def __init__(self, desc: str, total: int | None):
        self.p = None
        if sys.stderr.isatty() and total:
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

            self.p = Progress(TextColumn(desc), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                              transient=True)
            self.p.start()
            self.task = self.p.add_task(desc, total=total)

    def update(self, done: int, total: int) -> None:
        if self.p is not None:
            self.p.update(self.task, completed=done, total=total)

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()


def progress(items: Iterable[T], total: int | None = None, desc: str = "") -> Iterator[T]:
    """Iterate with a progress bar on stderr when it is a terminal."""
    bar = ProgressBar(desc, total)
    try:
        for k, item in enumerate(items, 1):
            yield item
            bar.update(k, total or k)
    finally:
        bar.close()
