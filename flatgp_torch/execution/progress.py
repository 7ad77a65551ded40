r"""Progress of a run of tasks: a tqdm bar on a terminal, plain lines in logs.

When the stream is not a TTY (CI, a log file, a pipe) a line is written each time another
:data:`LINE_FRACTION` of the tasks has completed, and on a completion at least
:data:`LINE_INTERVAL_S` seconds after the previous line, e.g.
``rollouts: 8/16 (50%), 3.2 s elapsed, about 3.2 s left``; inside the ``with`` block a
background thread also writes the line whenever :data:`LINE_INTERVAL_S` seconds pass without
one, so a stage whose tasks are long still reports (``rollouts: 0/30 (0%), 30.0 s elapsed, no
estimate yet``). The estimate of what remains assumes the remaining tasks take as long on
average as the completed ones, :math:`t_{left} = t_{elapsed} (N - k) / k`.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from types import TracebackType
from typing import TextIO

from tqdm import tqdm

LINE_FRACTION = 0.1
LINE_INTERVAL_S = 30.0


def _seconds(value: float) -> str:
    if value < 60.0:
        return f"{value:.1f} s"
    minutes, seconds = divmod(round(value), 60)
    return f"{minutes} min {seconds:02d} s"


class Progress:
    """Counts completed tasks out of ``total``; a context manager (closes the bar)."""

    def __init__(
        self,
        total: int,
        label: str,
        *,
        enabled: bool = True,
        stream: TextIO | None = None,
        interval: float = LINE_INTERVAL_S,
    ) -> None:
        self.total, self.label, self.done, self.interval = total, label, 0, interval
        self._lock = threading.Lock()
        self._stopped = threading.Event()
        self._heartbeat: threading.Thread | None = None
        self.stream = sys.stderr if stream is None else stream
        self.enabled = enabled and total > 0
        self.start = self.last_line = time.monotonic()
        self.next_fraction = LINE_FRACTION
        is_tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.bar = (
            tqdm(total=total, desc=label, unit="task", file=self.stream, leave=False)
            if self.enabled and is_tty
            else None
        )

    def advance(self, count: int) -> None:
        """Record ``count`` more completed tasks."""
        self.done += count
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(count)
            return
        with self._lock:
            now = time.monotonic()
            fraction = self.done / self.total
            if fraction + 1e-12 >= self.next_fraction or now - self.last_line >= self.interval:
                self.next_fraction = (
                    math.floor(fraction / LINE_FRACTION + 1e-9) + 1
                ) * LINE_FRACTION
                self._write(now)

    def _write(self, now: float) -> None:
        """Write the status line (the caller holds the lock)."""
        self.last_line = now
        self.stream.write(self.line(now - self.start) + "\n")
        self.stream.flush()

    def _beat(self) -> None:
        """The heartbeat thread: the line whenever ``interval`` seconds passed without one."""
        while not self._stopped.wait(self.interval / 4):
            with self._lock:
                now = time.monotonic()
                if now - self.last_line >= self.interval and self.done < self.total:
                    self._write(now)

    def line(self, elapsed: float) -> str:
        """The status line after ``elapsed`` seconds."""
        head = (
            f"{self.label}: {self.done}/{self.total} ({100 * self.done / self.total:.0f}%), "
            f"{_seconds(elapsed)} elapsed"
        )
        if self.done == 0:
            return f"{head}, no estimate yet"
        return f"{head}, about {_seconds(elapsed * (self.total - self.done) / self.done)} left"

    def __enter__(self) -> Progress:
        if self.enabled and self.bar is None:
            self._heartbeat = threading.Thread(target=self._beat, name="progress", daemon=True)
            self._heartbeat.start()
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        trace: TracebackType | None,
    ) -> None:
        self._stopped.set()
        if self._heartbeat is not None:
            self._heartbeat.join()
        if self.bar is not None:
            self.bar.close()
