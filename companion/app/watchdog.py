"""The command watchdog: the freshness of what was last SENT, whatever stalled the loop.

MAVSDK re-sends the last setpoint at 20 Hz by itself, so a stalled control loop would keep PX4
flying a stale command and PX4's own offboard-loss failsafe would never fire (mavsdk.md).  When
commanding is on and the last sent setpoint is older than ``safety.command_max_age_s``, the
watchdog disables sending, tells the flight core (:class:`~companion.app.core.WatchdogTrip`,
BEFORE the blocking stop, so that our own HOLD is never mistaken for a pilot) and, in OFFBOARD,
asks PX4 for HOLD itself.  :func:`stale_reason` is the decision (pure); :class:`CommandWatchdog`
runs it in its own thread for the real-time supervisor.

The same thread sends systemd's ``WATCHDOG=1`` keep-alives (:mod:`companion.app.service` decides
when: only while the control loop ticks), so that a hung loop also stops them.
"""

from __future__ import annotations

import logging
import math
import threading

from companion.app import service
from companion.app.core import WatchdogTrip

log = logging.getLogger("companion.app")


def stale_reason(now: float, commanding: bool, last_sent_t_s: float, max_age_s: float) -> str | None:
    """Why the watchdog must trip now, or None."""
    if not commanding:
        return None
    age = now - last_sent_t_s
    if age <= max_age_s:
        return None
    return f"watchdog: no fresh command for {age * 1e3:.0f} ms (limit {max_age_s * 1e3:.0f} ms)"


class CommandWatchdog:
    """A thread polling the link's last-sent time every ``min(5 ms, max_age / 10)``."""

    def __init__(self, app, stop: threading.Event, notifier=None):
        self.app, self.stop, self.notifier = app, stop, notifier
        self.max_age_s = app.profile.safety.command_max_age_s
        self.period_s = min(0.005, self.max_age_s / 10)
        self.keepalive_interval_s = getattr(notifier, "watchdog_s", None)
        self._last_keepalive = -math.inf
        self.thread = threading.Thread(target=self._run, name="companion-watchdog", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def join(self, timeout: float) -> None:
        self.thread.join(timeout)

    def _run(self) -> None:
        app = self.app
        while not self.stop.wait(self.period_s):
            link = app.link
            now = app.clock.now()
            if service.keepalive_due(now, self._last_keepalive, self.keepalive_interval_s, app.last_tick_t_s,
                                     app.stopping):
                self.notifier.send("WATCHDOG=1")
                self._last_keepalive = now
            reason = stale_reason(now, link.commanding, link.last_sent_t_s, self.max_age_s)
            if reason is None:
                continue
            link.disable_commanding()
            app.post(WatchdogTrip(reason))
            if app.core.engaged:
                res = link.emergency_stop()  # sending is already off; offboard stop -> HOLD
                log.error("%s; offboard stop -> HOLD: %s", reason, res.reason)
            else:
                log.error("%s (not in OFFBOARD: sending stopped)", reason)
