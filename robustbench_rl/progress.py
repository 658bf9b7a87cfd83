"""A one-line progress display for long stages: done/total, rate, current metrics and ETA (stderr)."""

from __future__ import annotations

import math
import sys
import time


def _fmt_time(seconds: float) -> str:
    if not math.isfinite(seconds):
        return "?"
    seconds = int(seconds)
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class Progress:
    def __init__(self, total: int, label: str, enabled: bool = True, unit: str = "steps", interval: float = 1.0):
        self.total, self.label, self.enabled, self.unit, self.interval = total, label, enabled, unit, interval
        self.start = time.perf_counter()
        self._last = 0.0
        self._tty = sys.stderr.isatty()
        self._printed = False

    def update(self, done: int, metrics: dict[str, float] | None = None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if not force and now - self._last < self.interval and done < self.total:
            return
        self._last = now
        elapsed = now - self.start
        rate = done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        shown = " ".join(f"{k.split('/')[-1]} {v:.4g}" for k, v in (metrics or {}).items())
        line = (f"{self.label}: {done}/{self.total} {self.unit} | {rate:.1f} {self.unit}/s | "
                f"{shown + ' | ' if shown else ''}elapsed {_fmt_time(elapsed)} ETA {_fmt_time(eta)}")
        if self._tty:
            sys.stderr.write("\r\033[K" + line)
        elif now - getattr(self, "_last_line", -1e9) >= 10.0 or done >= self.total:
            sys.stderr.write(line + "\n")  # a log file gets a line every 10 s, not a carriage-return mess
            self._last_line = now
        sys.stderr.flush()
        self._printed = True

    def close(self) -> None:
        if self.enabled and self._printed and self._tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
