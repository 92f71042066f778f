"""A one-line progress bar on stderr."""

from __future__ import annotations

import sys
import time


class Progress:
    """A one-line progress bar on stderr, shown only for renders longer than half a second."""

    def __init__(self, label: str, enabled: bool) -> None:
        self.label = label
        self.enabled = enabled and sys.stderr.isatty()
        self.start = time.perf_counter()
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        elapsed = time.perf_counter() - self.start
        if elapsed < 0.5 and not self.shown:
            return
        self.shown = True
        frac = done / total
        bar = "#" * int(30 * frac)
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {100 * frac:5.1f}%  {elapsed:5.1f}s, ~{eta:4.1f}s left")
        sys.stderr.flush()

    def steps(self, done: int, total: int, rate: float) -> None:
        """Frames done of ``total`` at ``rate`` per second (animations)."""
        if not self.enabled:
            return
        left = (total - done) / rate if rate > 0 else float("nan")
        sys.stderr.write(f"\r{self.label} [{'#' * int(30 * done / max(total, 1)):<30}] {done}/{total} "
                         f"steps, {rate:.1f} steps/s, {left:.0f} s left")
        sys.stderr.flush()
        self.shown = True

    def close(self) -> None:
        if self.shown:
            sys.stderr.write("\r" + " " * 79 + "\r")
            sys.stderr.flush()
