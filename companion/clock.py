"""The one source of time for the app, control and perception: an injected :class:`Clock`.

* :class:`MonotonicClock` (production, ``companion run`` and the real-time simulator):
  ``time.monotonic()``, shared by every process on one host, so frames, telemetry and the
  simulator's logs compare directly.
* :class:`SimClock` (the lockstep simulator): simulated seconds that advance only when the driver
  says so (``advance_to``); nothing reads the host's time, so a flight does not depend on how fast
  the host is.

Code below the drivers takes a clock (or plain ``t_s`` arguments) and never calls ``time.*`` for
the time of day; measuring how long a computation took (``time.perf_counter``) is a different
thing and stays where it is measured.
"""

from __future__ import annotations

import math
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    def now(self) -> float:
        """Seconds on this clock's time line (monotonic: never decreases)."""
        ...


class MonotonicClock:
    """``time.monotonic()``: the host's monotonic clock."""

    realtime = True

    def now(self) -> float:
        return time.monotonic()


class SimClock:
    """Simulated time, advanced by its driver only."""

    realtime = False

    def __init__(self, t0_s: float = 0.0):
        self._t = float(t0_s)

    def now(self) -> float:
        return self._t

    def advance_to(self, t_s: float) -> None:
        t = float(t_s)
        if not math.isfinite(t) or t < self._t:
            raise ValueError(f"simulated time may only move forward ({self._t} -> {t})")
        self._t = t


MONOTONIC = MonotonicClock()
