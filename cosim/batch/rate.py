"""A sweep's pace: runs per second and the time left, over a moving window of the runs finished lately.

With ``n(t)`` the runs finished by time t, the rate over the window is
``r = (n(t_last) - n(t_first)) / (t_last - t_first)``, where t_first is the oldest sample not
more than :data:`WINDOW_S` before t_last (the sample just before the window is kept as its start,
so a slow run still counts), and the time left is ``(total - n(t_last)) / r``. A rate over the
last half minute follows a sweep whose runs change pace (a point with longer runs, a worker
lost) and ignores its start-up, where a mean since the start would not.
"""
from __future__ import annotations

import time
from collections import deque

#: Length of the moving window, s.
WINDOW_S = 30.0


def clock_text(seconds: float) -> str:
    """``seconds`` as h:mm:ss (m:ss under an hour)."""
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m}:{s:02d}"


class RateWindow:
    """Runs/s and time left of ``total`` runs over the last ``window_s`` seconds (module docstring)."""

    def __init__(self, total: int, window_s: float = WINDOW_S, now: float | None = None):
        self.total, self.window_s = total, window_s
        self._samples: deque = deque([(time.monotonic() if now is None else now, 0)])

    def update(self, done: int, now: float | None = None) -> None:
        """``done`` runs finished by ``now`` (s, monotonic; default: now)."""
        t = time.monotonic() if now is None else now
        self._samples.append((t, done))
        while len(self._samples) > 2 and t - self._samples[1][0] >= self.window_s:
            self._samples.popleft()

    def rate(self) -> float | None:
        """Runs per second over the window (None before a run has finished in it)."""
        (t0, n0), (t1, n1) = self._samples[0], self._samples[-1]
        return (n1 - n0) / (t1 - t0) if n1 > n0 and t1 > t0 else None

    def left_s(self) -> float | None:
        """Seconds left at that rate (None without a rate)."""
        r = self.rate()
        return None if r is None else (self.total - self._samples[-1][1]) / r

    def text(self) -> str:
        """``"12.3 runs/s, 5:10 left"`` (``"-- runs/s"`` without a rate yet)."""
        r = self.rate()
        if r is None:
            return "-- runs/s"
        return f"{r:.3g} runs/s, {clock_text(self.left_s())} left"
