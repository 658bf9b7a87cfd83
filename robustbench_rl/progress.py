"""A one-line progress display for long stages: done/total, rate, current metrics and ETA (stderr).

The rate and ETA leave out the first ``warmup`` steps (a compiled step's compilation, DR-SAC's VAE
pre-training, a behavior policy's steps before its first update): steps of another cost, which
would make the ETA climb once the stage's real work starts.
"""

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
    def __init__(self, total: int, label: str, enabled: bool = True, unit: str = "steps", interval: float = 1.0,
                 warmup: int = 0):
        self.total, self.label, self.enabled, self.unit, self.interval = total, label, enabled, unit, interval
        self.start = time.perf_counter()
        self.warmup = max(0, min(warmup, total - 1)) if total > 0 else 0
        # (time, done) when the warm-up ended: the rate counts only what came after
        self._mark: tuple[float, int] | None = (self.start, 0) if self.warmup == 0 else None
        self._last = 0.0
        self._tty = sys.stderr.isatty()
        self._printed = False

    def update(self, done: int, metrics: dict[str, float] | None = None, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        if self._mark is None and done >= self.warmup:
            self._mark = (now, done)
        if not force and now - self._last < self.interval and done < self.total:
            return
        self._last = now
        elapsed = now - self.start
        rate = self.rate(done, now)
        eta = (self.total - done) / rate if rate > 0 else float("inf")
        shown = " ".join(f"{k.split('/')[-1]} {v:.4g}" for k, v in (metrics or {}).items())
        speed = f"{rate:.1f} {self.unit}/s" if self._mark is not None else "warm-up"
        line = (f"{self.label}: {done}/{self.total} {self.unit} | {speed} | "
                f"{shown + ' | ' if shown else ''}elapsed {_fmt_time(elapsed)} ETA {_fmt_time(eta)}")
        if self._tty:
            sys.stderr.write("\r\033[K" + line)
        elif now - getattr(self, "_last_line", -1e9) >= 10.0 or done >= self.total:
            sys.stderr.write(line + "\n")  # a log file gets a line every 10 s, not a carriage-return mess
            self._last_line = now
        sys.stderr.flush()
        self._printed = True

    def rate(self, done: int, now: float | None = None) -> float:
        """Steps per second since the warm-up ended (0 until a step after it is done)."""
        if self._mark is None:
            return 0.0
        t0, d0 = self._mark
        now = time.perf_counter() if now is None else now
        return (done - d0) / (now - t0) if done > d0 and now > t0 else 0.0

    def close(self) -> None:
        if self.enabled and self._printed and self._tty:
            sys.stderr.write("\n")
            sys.stderr.flush()
