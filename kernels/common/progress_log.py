"""Progress as occasional plain lines, for output that is not a terminal (a log file, a batch job).

A progress bar redraws one line in place; written to a file it is either silent (rich) or a
stream of carriage returns (tqdm), and with `--no-progress` there is nothing at all for the
minutes a scene render or a library build takes. `PeriodicLog` prints a line every
`interval_s` seconds and one when the work ends; work shorter than one interval prints nothing.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

LOG_INTERVAL_S = 30.0
"""Seconds between progress lines."""


def on_terminal(stream: TextIO | None = None) -> bool:
    """Whether `stream` (default stderr) is an interactive terminal (a bar can be drawn there)."""
    stream = sys.stderr if stream is None else stream
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


class PeriodicLog:
    """`update(n)` / `set(done, status)` like a bar; prints '<description>: done/total (pct) status,
    elapsed' lines every `interval_s` seconds, and at `close()` once any was printed."""

    def __init__(self, description: str, total: int | None = None, *, interval_s: float = LOG_INTERVAL_S,
                 stream: TextIO | None = None, clock: Callable[[], float] = time.monotonic):
        self.description, self.total, self.interval_s = description, total, interval_s
        self.stream = stream if stream is not None else sys.stderr
        self.clock = clock
        self.started = self.last = clock()
        self.done, self.status, self.printed = 0, "", 0

    def update(self, advance: int = 1, status: str | None = None) -> None:
        self.set(self.done + advance, status)

    def set(self, done: int, status: str | None = None) -> None:
        self.done = done
        if status is not None:
            self.status = status
        if self.clock() - self.last >= self.interval_s:
            self._print(self.status)

    def close(self) -> None:
        if self.printed:
            self._print("done" if self.total is None or self.done >= self.total else self.status)

    def _print(self, status: str) -> None:
        self.last = self.clock()
        count = f"{self.done}/{self.total} ({100.0 * self.done / self.total:.0f} %)" if self.total else f"{self.done}"
        elapsed = self.last - self.started
        tail = f" {status}" if status else ""
        print(f"{self.description}: {count}{tail}, {elapsed:.0f} s elapsed", file=self.stream, flush=True)
        self.printed += 1
