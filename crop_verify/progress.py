"""Progress of long work: a tqdm bar on a terminal, plain lines every few seconds anywhere else.

A bar redrawn with carriage returns is unreadable in a pipe or a log file, and tqdm disabled there prints nothing at
all; ``Progress`` prints one line (``desc: n/total unit (pct), elapsed, postfix``) at most every ``interval`` seconds
instead, and a last one on ``close``, so that a log shows how far the work got.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Mapping
from typing import Any, TextIO

LINE_INTERVAL = 10.0
"""Seconds between two plain progress lines."""


def is_tty(stream: TextIO) -> bool:
    """True when ``stream`` is an interactive terminal."""
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False


class Progress:
    """Counts ``n`` of ``total`` units; shows them as a bar (terminal) or as timed lines (pipe, log), or not at all.

    ``enabled=False`` shows nothing; ``tty`` overrides the terminal check (tests). ``clock`` is the time source.
    """

    def __init__(self, total: float, desc: str = "", unit: str = "it", initial: float = 0, *,
                 file: TextIO | None = None, enabled: bool = True, tty: bool | None = None,
                 interval: float = LINE_INTERVAL, unit_scale: bool = False, leave: bool = True,
                 bar_format: str | None = None, clock: Any = time.monotonic) -> None:
        self.total, self.desc, self.unit, self.n = total, desc, unit, initial
        self.file = file if file is not None else sys.stderr
        self.interval, self.unit_scale, self.clock = interval, unit_scale, clock
        self.postfix: dict[str, Any] = {}
        self.started = self.last = clock()
        self.printed_n: float | None = initial
        self.bar = None
        self.lines = enabled and not (is_tty(self.file) if tty is None else tty)
        if enabled and not self.lines:
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=self.file, leave=leave,
                            unit_scale=unit_scale, dynamic_ncols=True, bar_format=bar_format)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        """Add ``n`` units done."""
        self.n += n
        if self.bar is not None:
            self.bar.update(n)
        self._maybe_line()

    def set_postfix(self, values: Mapping[str, Any]) -> None:
        self.postfix = dict(values)
        if self.bar is not None:
            self.bar.set_postfix(self.postfix, refresh=False)

    def write(self, message: str) -> None:
        """Print ``message`` on its own line without breaking the bar."""
        if self.bar is not None:
            self.bar.write(message, file=self.file)
        else:
            print(message, file=self.file, flush=True)

    def close(self) -> None:
        """Close the bar, or print the last line if the count moved since the previous one."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
        elif self.lines and self.n != self.printed_n:
            self._line()
        self.lines = False

    def _maybe_line(self) -> None:
        if self.lines and self.clock() - self.last >= self.interval:
            self._line()

    def _line(self) -> None:
        now = self.clock()
        self.last, self.printed_n = now, self.n
        print(self.format_line(now - self.started), file=self.file, flush=True)

    def format_line(self, elapsed: float) -> str:
        """The plain line: ``desc: n/total unit (pct %), elapsed, key=value ...``."""
        count = f"{_amount(self.n, self.unit_scale)}/{_amount(self.total, self.unit_scale)} {self.unit}"
        pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
        extra = "".join(f", {k}={_value(v)}" for k, v in self.postfix.items())
        return f"{self.desc + ': ' if self.desc else ''}{count}{pct}, {_clock(elapsed)}{extra}"


def _amount(x: float, scale: bool) -> str:
    if scale and abs(x) >= 1000:
        for div, suffix in ((1e9, "G"), (1e6, "M"), (1e3, "k")):
            if abs(x) >= div:
                return f"{x / div:.3g}{suffix}"
    return f"{x:.4g}" if isinstance(x, float) else str(x)


def _value(v: Any) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)


def _clock(seconds: float) -> str:
    minutes, secs = divmod(int(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}:{minutes:02d}:{secs:02d}" if hours else f"{minutes:02d}:{secs:02d}"
