"""Progress of a long command on stderr: a bar redrawn in place when stderr is a
terminal, a plain line every tenth of the way when it is not (a log file or a
CI console gets a few lines, not thousands of carriage returns).

    with Progress("replay") as bar:
        for ...:
            bar.update(done / total, "12.5 s of 40 s")
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

BAR_WIDTH = 30
REDRAW_S = 0.1          # a terminal bar is redrawn at most this often
PLAIN_STEP = 0.1        # a plain line every 10 %


class Progress:
    def __init__(self, what: str, stream: TextIO | None = None, enabled: bool = True,
                 clock=time.monotonic) -> None:
        self.what = what
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = enabled
        self.clock = clock
        try:
            self.tty = bool(self.stream.isatty())
        except (AttributeError, ValueError):
            self.tty = False
        self.fraction = 0.0
        self._last_draw = -float("inf")
        self._next_plain = 0.0
        self._drawn = False

    def update(self, fraction: float, note: str = "") -> None:
        if not self.enabled:
            return
        self.fraction = min(max(float(fraction), 0.0), 1.0)
        if self.tty:
            now = self.clock()
            if now - self._last_draw < REDRAW_S and self.fraction < 1.0:
                return
            self._last_draw = now
            n = int(self.fraction * BAR_WIDTH)
            self.stream.write(f"\r{self.what} [{'#' * n}{'.' * (BAR_WIDTH - n)}] {self.fraction * 100:5.1f}%"
                              f"{' ' + note if note else ''}\x1b[K")
            self._drawn = True
        elif self.fraction >= self._next_plain - 1e-9:
            self.stream.write(f"{self.what}: {self.fraction * 100:3.0f}%{' ' + note if note else ''}\n")
            self._next_plain = (int(self.fraction / PLAIN_STEP + 1e-9) + 1) * PLAIN_STEP
        self.stream.flush()

    def close(self) -> None:
        if self.enabled and self.tty and self._drawn:
            self.stream.write("\n")
            self.stream.flush()
            self._drawn = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
