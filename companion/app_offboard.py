"""Engaging and handing back: OFFBOARD start, arming, yielding to the pilot, the hand-back.

A mixin of :class:`companion.app.App`.  Promises: a refusal is reported and never retried; a
hand-back stops sending FIRST (synchronously) and then asks PX4 for HOLD (offboard stop) only
when OFFBOARD is ours; yielding to a pilot never requests a mode; when the hand-back cannot
land (dead link) no setpoint is sent, so PX4's own offboard-loss failsafe takes over.
"""

from __future__ import annotations

import asyncio
import logging
import time

from companion.app_state import FlightState

log = logging.getLogger("companion.app")
S = FlightState


class AppOffboard:
    def _engage(self, now: float, reason: str) -> None:
        self._engaged, self._seen_offboard, self._engaged_t = True, False, now
        self.command_source.reset()
        self._transition(S.OFFBOARD_TRACKING, reason)

    def _cancel_start(self) -> None:
        if self._start_task is not None and not self._start_task.done():
            self._start_task.cancel()
        self._start_task = None

    async def _start_offboard(self) -> None:
        res = await self.link.start_offboard()
        if self.state != S.ARMED_STREAMING:
            if res.ok:  # we gave up meanwhile: do not leave PX4 in OFFBOARD without us
                log.warning("OFFBOARD granted after the app gave up: offboard stop -> HOLD")
                await self.link.stop_offboard()
            return
        if res.ok:
            self._engage(time.monotonic(), "OFFBOARD accepted by PX4")
        else:
            self.counters.offboard_refused += 1
            self.link.disable_commanding()
            self._release_target()
            log.error("OFFBOARD refused by the autopilot (%s): not retrying; PX4 keeps its mode", res.reason)
            self._transition(S.WAITING_FOR_TARGET, f"offboard refused by the autopilot: {res.reason}")

    async def _arm(self) -> None:
        res = await self.link.arm()
        if not res.ok:
            self.counters.arm_failures += 1
            self._release_target()
            log.error("arming refused (%s): target released", res.reason)
        self._arm_task = None

    def _release_target(self) -> None:
        self._selected = False
        self._pending_point = None
        if self.tracker is not None:
            try:
                with self._tracker_lock:
                    self.tracker.release()
            except Exception as e:
                log.error("tracker release failed: %s", e)
        self._estimate = None

    def _begin_handback(self, reason: str, request_hold: bool = True) -> None:
        """Stop commanding NOW (synchronously), then offboard stop -> HOLD in a task."""
        self.link.disable_commanding()
        self._cancel_start()
        if self.state in (S.HANDING_BACK, S.DONE):
            return
        was_engaged = self._engaged
        self.counters.handbacks += 1
        self._transition(S.HANDING_BACK, reason)
        self._release_target()
        self._handback_task = asyncio.ensure_future(self._finish_handback(reason, request_hold and was_engaged))

    async def _finish_handback(self, reason: str, request_hold: bool) -> None:
        if request_hold:
            res = await self.link.stop_offboard()
            if not res.ok:
                self.counters.handback_failures += 1
                log.error("offboard stop -> HOLD failed (%s); no setpoints are sent, so PX4's offboard-loss "
                          "failsafe takes over", res.reason)
        self._engaged = False
        self._after_handback(f"handed back to PX4 ({reason})")

    def _after_handback(self, reason: str) -> None:
        self.command_source.reset()
        if self.profile.safety.exit_when_done:
            self._transition(S.DONE, reason)
            self.request_stop(reason)
        else:
            self._transition(S.WAITING_FOR_TARGET, reason)
