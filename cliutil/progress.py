"""Progress on a terminal for the long commands of ``amb-hil``, ``ambctl`` and the demo.

In the manner of pip and cargo: :class:`Progress` draws one self-overwriting line
``LABEL [#####.....] 12/48 points  25%  ETA 0:41`` on a stream that is a terminal, and
:meth:`Progress.note` prints a plain line above it (``compiling ... done in 17.9 s``).  When the
stream is not a terminal (piped, a log, journald) or the caller turns it off (``--json``), it
writes nothing at all, so scripts see only the command's own output.

Lives in ``cliutil`` beside ``cliutil.args``: the leaf that ``hil_sim`` and ``daemon`` may both
import; imports the standard library only.  Pure Python; not real-time code.
"""

from __future__ import annotations

import shutil
import sys
import time
from typing import TextIO


def _clock(seconds: float) -> str:
    s = int(round(max(0.0, seconds)))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    """A done/total bar with the elapsed time and an ETA, on a terminal only.

    ``enabled`` defaults to ``stream.isatty()``; pass ``False`` for ``--json``.  ETA is the
    remaining count at the average rate since the first :meth:`update` (so a slow start —
    compiling — does not distort it)."""

    def __init__(self, label: str, total: int, unit: str = "", stream: TextIO | None = None,
                 enabled: bool | None = None, min_interval: float = 0.1):
        self.stream = sys.stderr if stream is None else stream
        if enabled is None:
            enabled = bool(getattr(self.stream, "isatty", lambda: False)())
        self.enabled = enabled
        self.label = label
        self.total = max(0, int(total))
        self.unit = unit
        self.min_interval = min_interval
        self.done = 0
        self._t0: float | None = None
        self._d0 = 0
        self._last_draw = 0.0
        self._drawn = False

    # ---------------------------------------------------------------------------------------
    def start(self, total: int | None = None) -> None:
        """The work starts now, from 0 done (elapsed time and ETA count from here)."""
        if total is not None:
            self.total = max(0, int(total))
        self._t0, self._d0, self.done = time.monotonic(), 0, 0

    def note(self, text: str) -> None:
        """A line of its own (above the bar, which is redrawn on the next update)."""
        if not self.enabled:
            return
        self._clear()
        self.stream.write(text + "\n")
        self.stream.flush()

    def update(self, done: int, total: int | None = None) -> None:
        """Set the count done (and the total, if it changed); redraws at most every
        ``min_interval`` s, and always at the end."""
        if total is not None:
            self.total = max(0, int(total))
        self.done = max(0, int(done))
        now = time.monotonic()
        if self._t0 is None:
            self._t0, self._d0 = now, self.done
        if not self.enabled:
            return
        if self.done < self.total and now - self._last_draw < self.min_interval:
            return
        self._last_draw = now
        self._draw(now)

    def close(self, text: str | None = None) -> None:
        """Remove the bar; print ``text`` (a summary line) if given."""
        if not self.enabled:
            return
        self._clear()
        if text:
            self.stream.write(text + "\n")
        self.stream.flush()

    # ---------------------------------------------------------------------------------------
    def line(self, now: float | None = None) -> str:
        """The bar's text (without the carriage return)."""
        now = time.monotonic() if now is None else now
        total = self.total
        frac = min(1.0, self.done / total) if total else 0.0
        elapsed = 0.0 if self._t0 is None else now - self._t0
        rate_n = self.done - self._d0
        if self.done >= total and total:
            eta = "done"
        elif rate_n > 0 and elapsed > 0:
            eta = "ETA " + _clock((total - self.done) * elapsed / rate_n)
        else:
            eta = "ETA -:--"
        unit = f" {self.unit}" if self.unit else ""
        tail = f" {self.done}/{total}{unit} {frac * 100:3.0f}%  {_clock(elapsed)}  {eta}"
        cols = shutil.get_terminal_size((80, 24)).columns
        width = max(10, min(40, cols - len(self.label) - len(tail) - 4))
        fill = int(round(frac * width))
        return f"{self.label} [{'#' * fill}{'.' * (width - fill)}]{tail}"

    def _draw(self, now: float) -> None:
        self.stream.write("\r" + self.line(now) + "\x1b[K")
        self.stream.flush()
        self._drawn = True

    def _clear(self) -> None:
        if self._drawn:
            self.stream.write("\r\x1b[K")
            self._drawn = False
