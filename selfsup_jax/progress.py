"""Progress lines (count, rate, ETA) for long-running steps, printed to stderr."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def _format_seconds(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


class Progress:
    """Reports `label: done/total (pct) rate/s ETA` at most every `interval` seconds.

        progress = Progress("render", total=300, unit="frames")
        for ...: progress.update()
        progress.close()
    """

    def __init__(self, label: str, total: int | None = None, unit: str = "it",
                 interval: float = 2.0, stream=None):
        self.label, self.total, self.unit, self.interval = label, total, unit, interval
        self.stream = stream or sys.stderr
        self.done = 0
        self._start = time.perf_counter()
        self._last = -float("inf")

    def line(self, extra: str = "") -> str:
        elapsed = time.perf_counter() - self._start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        parts = [f"{self.label}: {self.done}"]
        if self.total:
            parts[0] += f"/{self.total} ({100.0 * self.done / self.total:.0f}%)"
        parts.append(f"{rate:.2f} {self.unit}/s")
        parts.append(f"elapsed {_format_seconds(elapsed)}")
        if self.total and rate > 0:
            parts.append(f"ETA {_format_seconds((self.total - self.done) / rate)}")
        if extra:
            parts.append(extra)
        return "  ".join(parts)

    def update(self, n: int = 1, extra: str = "") -> None:
        self.done += n
        now = time.perf_counter()
        if now - self._last >= self.interval or (self.total and self.done >= self.total):
            self._last = now
            print(self.line(extra), file=self.stream, flush=True)

    def close(self, extra: str = "") -> float:
        """Prints the final line; returns the elapsed seconds."""
        print(self.line(extra), file=self.stream, flush=True)
        return time.perf_counter() - self._start


def track(items: Iterable[T], label: str, total: int | None = None, unit: str = "it") -> Iterator[T]:
    """Iterates over `items`, reporting progress."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    progress = Progress(label, total, unit)
    for item in items:
        yield item
        progress.update()
    progress.close()
