"""The real-time tick clock: an asyncio Event set once per ``1 / rate_hz`` on absolute deadlines.

asyncio's selector rounds timeouts to whole milliseconds and each wake-up costs a little, so
``asyncio.sleep(deadline - now)`` lets the phase walk (10.2-10.4 ms median period measured here at
100 Hz).  ``time.sleep`` in a thread is precise to ~0.1 ms; the thread only sets an Event
(idempotent: a stalled loop never gets a burst of queued ticks), and when it falls more than a
period behind it resyncs instead of catching up.  Deadlines are on the app's clock, which must
be a real-time one (the lockstep simulator has no ticker: its driver calls the tick itself).
"""

from __future__ import annotations

import asyncio
import threading
import time
from typing import Callable


class Ticker:
    def __init__(self, clock, rate_hz: float, loop: asyncio.AbstractEventLoop, stopped: Callable[[], bool]):
        if not getattr(clock, "realtime", True):
            raise ValueError("the real-time ticker needs a real-time clock")
        self.clock, self.dt = clock, 1.0 / float(rate_hz)
        self.loop, self.stopped = loop, stopped
        self.event = asyncio.Event()
        self.thread = threading.Thread(target=self._run, name="companion-clock", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def _run(self) -> None:
        dt, now = self.dt, self.clock.now
        t_next = now()
        while not self.stopped():
            t_next += dt
            d = t_next - now()
            if d > 0:
                time.sleep(d)
            elif d < -dt:
                t_next = now()  # far behind: resync, never catch up in a burst
            try:
                self.loop.call_soon_threadsafe(self.event.set)
            except RuntimeError:  # loop closed
                return
