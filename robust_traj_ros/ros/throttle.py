"""Log messages throttled per kind of event, not per line of code.

rclpy's ``throttle_duration_sec`` keeps one timer per *call site*: a node that reports
every refused input through one method (``_reject(kind, text)``) then logs the first
refusal and drops every other kind for the throttle period, so a stale estimate hides a
NaN state that follows it. :class:`KeyedThrottle` keeps one timer per key (the kind of
refusal): each kind is logged at most once per period, and a new kind at once. The
counters in the nodes' diagnostics count every refusal either way.
"""

from __future__ import annotations

import time
from typing import Callable, Hashable

__all__ = ["KeyedThrottle"]


class KeyedThrottle:
    """At most one message per key and ``period_s`` (on ``clock``, wall time by default:
    a log is for the operator, whatever clock the node runs on)."""

    def __init__(self, period_s: float, clock: Callable[[], float] = time.monotonic):
        self.period_s = float(period_s)
        self._clock = clock
        self._last: dict[Hashable, float] = {}

    def allow(self, key: Hashable, period_s: float | None = None) -> bool:
        """May a message of ``key`` be logged now (``period_s``: this key's period instead
        of the default)? Yes for a key not logged within the period, and that is then
        its last message."""
        now = self._clock()
        last = self._last.get(key)
        if last is not None and now - last < (self.period_s if period_s is None else period_s):
            return False
        self._last[key] = now
        return True
