"""Progress of a training run: a tqdm bar on a terminal, plain lines in a log file.

A tqdm bar redraws itself with carriage returns, so ``modem train ... > log.txt 2>&1`` would
hold the whole run on one line. :func:`progress_bar` returns the bar only when its stream is a
terminal; otherwise a :class:`PlainProgress` with the same small interface (``update``,
``set_postfix``, ``n``, ``close``, a context manager) that prints a line at every tenth of the
run and at least every ``every_s`` seconds, and never a carriage return (issue 12).
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from typing import IO, Any, Protocol


class ProgressBar(Protocol):
    """What the training loops use of a progress bar (tqdm's names)."""

    n: int

    def update(self, n: int = 1) -> Any: ...

    def set_postfix(self, **kwargs: Any) -> Any: ...

    def close(self) -> None: ...

    def __enter__(self) -> ProgressBar: ...

    def __exit__(self, *exc: object) -> Any: ...


def is_terminal(stream: IO[str] | None) -> bool:
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


def progress_bar(
    total: int,
    initial: int = 0,
    *,
    unit: str = "step",
    file: IO[str] | None = None,
    every_s: float = 60.0,
) -> ProgressBar:
    """A progress bar from ``initial`` to ``total`` on ``file`` (default stderr, as tqdm's):
    tqdm on a terminal, else :class:`PlainProgress` lines."""
    stream = file if file is not None else sys.stderr
    if is_terminal(stream):
        from tqdm import tqdm

        return tqdm(total=total, initial=initial, unit=unit, dynamic_ncols=True, file=stream)
    return PlainProgress(total, initial, unit=unit, file=stream, every_s=every_s)


def write_line(message: str) -> None:
    """Print ``message`` on stdout: above a tqdm bar on a terminal; plainly and flushed
    otherwise, so that it keeps its place among the progress lines of a log file."""
    if is_terminal(sys.stdout):
        from tqdm import tqdm

        tqdm.write(message)
    else:
        print(message, flush=True)


def format_duration(seconds: float) -> str:
    """``42s``, ``3m05s``, ``2h07m``; ``?`` when unknown."""
    if not math.isfinite(seconds) or seconds < 0:
        return "?"
    s = round(seconds)
    if s < 60:
        return f"{s}s"
    if s < 3600:
        return f"{s // 60}m{s % 60:02d}s"
    return f"{s // 3600}h{s % 3600 // 60:02d}m"


class PlainProgress:
    """Progress lines for a log file: one when ``n`` enters a new tenth of ``total`` and one
    when ``every_s`` seconds passed since the last (checked at each ``update`` and
    ``set_postfix``), plus one at ``close`` unless the last line was at the same step. The
    speed and the ETA are those since the previous line (phases run at different speeds), and
    a new ``phase`` in ``set_postfix`` starts them afresh: the time before it (phase 1's BC
    updates, phase 2's model pretraining) moved no step, so it would halve the first speed. A
    line at the same step as the one before (the new success after an evaluation) repeats that
    line's speed and ETA instead of "0.0 steps/s, ETA ?"::

        progress: step 1200/6000 (20%), phase interact, success 0.45, 35.1 steps/s, ETA 2m17s
    """

    def __init__(
        self,
        total: int,
        initial: int = 0,
        *,
        unit: str = "step",
        file: IO[str] | None = None,
        every_s: float = 60.0,
        marks: int = 10,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.total = max(int(total), 1)
        self.n = int(initial)
        self.unit = unit
        self.file = file
        self.every_s = every_s
        self.marks = marks
        self.clock = clock
        self.postfix: dict[str, Any] = {}
        self._initial = self._last_n = self.n
        self._last_time = clock()
        self._last_rate = float("nan")  # the speed the last line showed
        self._last_mark = self._mark(self.n)
        self._closed = False

    def _mark(self, n: int) -> int:
        return n * self.marks // self.total

    def update(self, n: int = 1) -> None:
        self.n += int(n)
        self._maybe_print()

    def set_postfix(self, **kwargs: Any) -> None:
        if "phase" in kwargs and kwargs["phase"] != self.postfix.get("phase"):
            self._last_time, self._last_n = self.clock(), self.n
            self._last_rate = float("nan")
        self.postfix = dict(kwargs)
        self._maybe_print()

    def _maybe_print(self) -> None:
        mark = self._mark(self.n)
        if mark > self._last_mark or self.clock() - self._last_time >= self.every_s:
            self._last_mark = max(mark, self._last_mark)
            self.print_line()

    def _speed(self) -> float:
        """Steps per second since the last line; with no step since, or steps that arrived at
        once within a second of it (``num_envs``: a batch's episodes are counted together
        after its updates, right after an evaluation's line), the last line's speed, or none
        ("?") where no line has one yet (the first line of a resumed run's phase)."""
        elapsed = self.clock() - self._last_time
        if self.n == self._last_n or elapsed < 1.0:
            return self._last_rate
        return (self.n - self._last_n) / elapsed if elapsed > 0 else float("nan")

    def line(self, rate: float) -> str:
        """The progress line for the current state at ``rate`` steps per second."""
        remaining = (self.total - self.n) / rate if rate > 0 else float("nan")
        parts = [f"{self.unit} {self.n}/{self.total} ({100 * self.n / self.total:.0f}%)"]
        parts += [f"{key} {value}" for key, value in self.postfix.items()]
        parts.append(f"{rate:.1f} {self.unit}s/s" if math.isfinite(rate) else f"? {self.unit}s/s")
        parts.append(f"ETA {format_duration(remaining)}" if self.n < self.total else "done")
        return "progress: " + ", ".join(parts)

    def print_line(self) -> None:
        self._last_rate = self._speed()
        out = self.file if self.file is not None else sys.stderr
        print(self.line(self._last_rate), file=out, flush=True)
        self._last_time = self.clock()
        self._last_n = self.n

    def close(self) -> None:
        if not self._closed and self._last_n != self.n:
            self.print_line()
        self._closed = True

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
