"""What the app tells its service manager, and when: pure decisions (systemd's notify protocol).

* ``READY=1`` once the autopilot link is up (the core's CONNECTING -> WAITING_FOR_TARGET): the unit
  counts as started only then, so a start-up that never finds PX4 fails the start;
* ``STATUS=<flight state>: <reason>`` on every state change (``systemctl status`` shows it);
* ``WATCHDOG=1`` every half of systemd's interval, from the command watchdog's thread, and only while
  the control loop is healthy (it ticked in the last :data:`LOOP_MAX_GAP_S`): a hung loop stops the
  keep-alives and systemd restarts the unit (the command watchdog has handed back to PX4 by then);
* ``STOPPING=1`` when the stop begins.

:class:`companion.io.sd_notify.SdNotifier` carries the lines; this module decides them.
"""

from __future__ import annotations

LOOP_MAX_GAP_S = 0.5  # a control loop that has not ticked for this long is not healthy


def on_transition(old: str, new: str, reason: str) -> list[str]:
    lines = ["READY=1"] if old == "CONNECTING" and new != "DONE" else []
    return lines + [f"STATUS={new}: {reason}"]


def on_stop(reason: str) -> list[str]:
    return ["STOPPING=1", f"STATUS=stopping: {reason}"]


def loop_healthy(now: float, last_tick_t_s: float, max_gap_s: float = LOOP_MAX_GAP_S) -> bool:
    return now - last_tick_t_s <= max_gap_s


def keepalive_due(now: float, last_keepalive_t_s: float, watchdog_interval_s: float | None,
                  last_tick_t_s: float, stopping: bool = False) -> bool:
    """Send ``WATCHDOG=1`` now?  Every half interval (sd_watchdog_enabled(3)), while the loop is
    healthy, and not once the stop has begun (STOPPING=1: the loop is ending on purpose)."""
    if watchdog_interval_s is None or stopping:
        return False
    return now - last_keepalive_t_s >= watchdog_interval_s / 2 and loop_healthy(now, last_tick_t_s)
