"""The threads around the App's asyncio loop: the tick clock, the watchdog, the perception worker.

A mixin of :class:`companion.app.App` (split out to keep each module small).  What each promises:
* clock: ``time.sleep`` on absolute monotonic deadlines sets an asyncio Event per period, so the
  loop ticks at ``controller.rate_hz`` without phase walk and without bursts after a stall;
* watchdog: if commanding is on and the last SENT setpoint is older than
  ``safety.command_max_age_s``, it disables sending and (in OFFBOARD) asks PX4 for HOLD itself,
  whatever stalled the loop;
* perception worker: newest frame -> ``perception.process(frame, tracker.mask_box())`` ->
  ``tracker.select_point`` (a pending point prompt) or ``tracker.update``, the tracker behind
  the App's lock; nothing here blocks the loop, and nothing raises out of the thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import threading
import time

from companion.app_state import FlightState
from companion.messages import TrackState

log = logging.getLogger("companion.app")
S = FlightState


class AppWorkers:
    @staticmethod
    def _image_kw(method, frame) -> dict:
        """``{"image_bgr": ...}`` when the tracker method takes the frame (its template layer), else {}."""
        if frame is None:
            return {}
        try:
            takes = "image_bgr" in inspect.signature(method).parameters
        except (TypeError, ValueError):
            takes = False
        return {"image_bgr": frame.image_bgr} if takes else {}

    def _tracker_guard(self):
        """The app lock around a tracker call that may be slow (update, select_*, mask_box) -- or
        none when the tracker is safe to ``predict`` concurrently (its own lock, held sub-ms): holding
        the app lock across its pixel work would make the IMU-rate predict skip (``predict_skipped``)."""
        return contextlib.nullcontext() if getattr(self.tracker, "concurrent_predict", False) else self._tracker_lock

    def _start_threads(self) -> None:
        self._threads = [threading.Thread(target=self._watchdog, name="companion-watchdog", daemon=True)]
        if self.camera is not None:
            self.camera.start()
            self._threads.append(threading.Thread(target=self._perception_worker, name="companion-perception",
                                                  daemon=True))
        for t in self._threads:
            t.start()

    async def _control_loop(self) -> None:
        """Ticks paced by a clock thread on absolute monotonic deadlines.

        asyncio's selector rounds timeouts to whole milliseconds and each wake-up costs a little,
        so ``sleep(deadline - now)`` lets the phase walk (10.2-10.4 ms median period measured
        here at 100 Hz).  ``time.sleep`` in a thread is precise to ~0.1 ms; it only sets an
        Event (idempotent: a stalled loop never gets a burst of queued ticks).
        """
        dt = 1.0 / self.profile.controller.rate_hz
        tick = asyncio.Event()
        loop = self._loop

        def clock() -> None:
            t_next = time.monotonic()
            while not self._threads_stop.is_set() and not self._stop_event.is_set():
                t_next += dt
                d = t_next - time.monotonic()
                if d > 0:
                    time.sleep(d)
                elif d < -dt:
                    t_next = time.monotonic()  # far behind: resync, never catch up in a burst
                try:
                    loop.call_soon_threadsafe(tick.set)
                except RuntimeError:  # loop closed
                    return

        self._clock = threading.Thread(target=clock, name="companion-clock", daemon=True)
        self._clock.start()
        stop_wait = asyncio.ensure_future(self._stop_event.wait())
        last = time.monotonic()
        try:
            while not self._stop_event.is_set() and self.state != S.DONE:
                tick_wait = asyncio.ensure_future(tick.wait())
                await asyncio.wait({tick_wait, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
                if not tick_wait.done():
                    tick_wait.cancel()
                    break
                tick.clear()
                now = time.monotonic()
                if now - last > 1.5 * dt:
                    self.counters.overruns += 1
                    self.counters.max_late_ms = max(self.counters.max_late_ms, (now - last - dt) * 1e3)
                last = now
                try:
                    self._tick(now)
                except Exception:  # a bug in a tick must end in a hand-back, not a crash
                    log.exception("control tick failed")
                    self._begin_handback("internal error in the control tick")
                self.counters.ticks += 1
        finally:
            stop_wait.cancel()

    # ------------------------------------------------------------------ threads
    def _watchdog(self) -> None:
        """Freshness of what was last SENT: catches a stalled loop, whatever stalled it."""
        max_age = self.profile.safety.command_max_age_s
        period = min(0.005, max_age / 10)
        while not self._threads_stop.wait(period):
            link = self.link
            if not link.commanding:
                continue
            age = time.monotonic() - link.last_sent_t_s
            if age <= max_age:
                continue
            reason = f"watchdog: no fresh command for {age * 1e3:.0f} ms (limit {max_age * 1e3:.0f} ms)"
            link.disable_commanding()
            # tell the loop BEFORE the (blocking) stop, so it never mistakes our own HOLD for a pilot
            self._watchdog_reason = reason
            if self._engaged:
                res = link.emergency_stop()  # sending is already off; offboard stop -> HOLD
                log.error("%s; offboard stop -> HOLD: %s", reason, res.reason)
            else:
                log.error("%s (not in OFFBOARD: sending stopped)", reason)

    def _perception_worker(self) -> None:
        cam, per, trk = self.camera, self.perception, self.tracker
        while not self._threads_stop.is_set():
            frame = cam.latest()
            if frame is None:
                self._threads_stop.wait(0.002)
                continue
            self._last_frame_t = time.monotonic()
            self._frame = frame
            self.counters.frames += 1
            self._notify("on_frame", frame)
            if per is None:
                continue
            mask = None
            if trk is not None and self._selected:
                with self._tracker_guard():
                    mask = trk.mask_box()
            try:
                dets = per.process(frame, mask)
            except Exception as e:
                self.counters.perception_errors += 1
                if self.counters.perception_errors <= 3:
                    log.error("perception failed on frame %d: %s", frame.seq, e)
                continue
            self._dets = dets
            self._notify("on_detections", frame, dets)
            if trk is None:
                continue
            est = None
            try:
                with self._tracker_lock:
                    point, self._pending_point = self._pending_point, None
                with self._tracker_guard():
                    if point is not None:
                        x, y = point
                        est = trk.select_point(dets, x, y, **self._image_kw(trk.select_point, frame))
                        self._selected = est.state != TrackState.IDLE
                        log.info("target selected at (%.0f, %.0f): %s", x, y, est.state.value)
                    elif self._selected:
                        est = trk.update(dets, **self._image_kw(trk.update, frame))
            except Exception as e:
                self.counters.tracker_errors += 1
                log.error("tracker update failed: %s", e)
            if est is not None:
                self._estimate = est
                self._notify("on_estimate", est)
                if est.state in (TrackState.COASTING, TrackState.LOST):
                    # re-detection: the next frame's proposals search the whole frame, not only
                    # around the (possibly wrong) prediction
                    ask = getattr(getattr(per, "detector", None), "request_full_search", None)
                    if ask is not None:
                        ask()
