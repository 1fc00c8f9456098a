"""One progress display for long commands: a rich bar with rate and ETA on a terminal, plain periodic lines
("desc: done/total, rate/s, ETA m:ss") on stderr when it is not one (logs, CI, pipes)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")

#: seconds between two plain lines when stderr is not a terminal
PLAIN_EVERY_S = 10.0


def _clock(s: float) -> str:
    s = max(0, int(round(s)))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class ProgressBar:
    """Fed by ``update(done, total)`` callbacks. On a terminal: a rich bar (done/total, items per second,
    time remaining); otherwise a plain line on ``stream`` at most every ``every_s`` seconds and one at the
    end, so that a log shows the rate and ETA too. ``unit``: what is counted (frames, images, trials)."""

    def __init__(self, desc: str, total: int | None, unit: str = "", stream=None, every_s: float = PLAIN_EVERY_S,
                 tty: bool | None = None):
        self.desc, self.total, self.unit = desc, total, unit
        self.stream = stream if stream is not None else sys.stderr
        self.every_s = every_s
        self.t0 = time.monotonic()
        self.last_line = self.t0
        self.done = 0
        self.note = ""  # shown after the rate, e.g. a robot's lag behind its camera
        self.p = None
        is_tty = self.stream.isatty() if tty is None else tty
        self.plain = not is_tty
        if is_tty and total:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.p = Progress(TextColumn(desc), BarColumn(), MofNCompleteColumn(),
                              TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), TextColumn("ETA"),
                              TimeRemainingColumn(), transient=True)
            self.p.start()
            self.task = self.p.add_task(desc, total=total, rate="")

    def rate(self) -> float:
        dt = time.monotonic() - self.t0
        return self.done / dt if dt > 0 else 0.0

    def line(self) -> str:
        """The plain line: 'desc: 40/227 frames, 3.1/s, ETA 1:00'."""
        r = self.rate()
        tot = self.total or 0
        eta = f", ETA {_clock((tot - self.done) / r)}" if r > 0 and tot > self.done else ""
        unit = f" {self.unit}" if self.unit else ""
        note = f", {self.note}" if self.note else ""
        return f"{self.desc}: {self.done}/{tot or '?'}{unit}, {r:.1f}/s{note}{eta}"

    def update(self, done: int, total: int | None = None) -> None:
        self.done = done
        if total:
            self.total = total
        if self.p is not None:
            note = f" {self.note}" if self.note else ""
            self.p.update(self.task, completed=done, total=self.total, rate=f"{self.rate():.1f}/s{note}")
        elif self.plain and time.monotonic() - self.last_line >= self.every_s:
            self.last_line = time.monotonic()
            print(self.line(), file=self.stream, flush=True)

    def close(self) -> None:
        if self.p is not None:
            self.p.stop()
        elif self.plain and self.done and (not self.total or self.done >= self.total):  # (not after an error)
            print(self.line() + f", done in {_clock(time.monotonic() - self.t0)}", file=self.stream, flush=True)


def progress(items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "") -> Iterator[T]:
    """Iterate with a progress display on stderr (see :class:`ProgressBar`)."""
    bar = ProgressBar(desc, total, unit)
    try:
        for k, item in enumerate(items, 1):
            yield item
            bar.update(k, total or k)
    finally:
        bar.close()
