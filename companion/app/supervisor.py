"""The real-time supervisor: ``companion run``'s driver of the flight core (asyncio + MAVSDK).

``await App(...).run()``: connect; then tick at ``controller.rate_hz`` (the :class:`Ticker`'s
absolute deadlines on the app's real-time clock, no drift), the camera and the perception worker
in their own threads, the command watchdog in another; the requests of the core (OFFBOARD, arm,
offboard stop) as asyncio tasks whose answers go back to the core.  One place where the state
changes (the core, through :meth:`FlightApp.apply`) and one orderly way out (:meth:`_shutdown`).

Safety (what the app promises; the decisions are :mod:`companion.app.core`'s):
* OFFBOARD is requested only after ``safety.pre_offboard_stream_s`` of streamed setpoints
  ("pilot": never requested, the app waits for the pilot to switch).  A refusal is reported
  (state reason, ``offboard_refused``) and the app stops streaming; it never retries by itself.
* Every command is sanitised (finite, unit q, tilt and thrust limits) and must be younger than
  ``safety.command_max_age_s``.  A watchdog THREAD checks the freshness of what was last sent:
  when the loop stalls (a blocking command source, anything) it disables sending and asks PX4
  for HOLD, so MAVSDK's 20 Hz re-send of the last setpoint never keeps flying it.
* Heartbeat loss, stale or non-finite telemetry, a command source that raises: stop commanding,
  hand back (offboard stop -> HOLD).  The pilot leaving OFFBOARD: yield, never switch back.
* SIGTERM / SIGINT (or :meth:`App.request_stop`), in every state: hand back if engaged, stop and
  JOIN every thread the app started (ticker, watchdog, perception worker, camera), then MAVSDK
  (plugins, then the instance), all within :data:`STOP_BUDGET_S` of the request; ``run()`` returns
  0.  A thread that outlives its bounded join (a torch pass longer than the budget) is named in the
  log; ``companion run`` then ends the process without interpreter finalization (see there).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import math
import signal
import threading

from companion.app import core as C
from companion.app import service
from companion.app.flight import FlightApp
from companion.app.state import FlightState
from companion.app.ticker import Ticker
from companion.app.watchdog import CommandWatchdog
from companion.clock import MONOTONIC as _HOST  # the stop budget is a host deadline, whatever clock the app flies on
from companion.io.autopilot import LinkError
from companion.io.sd_notify import SdNotifier

log = logging.getLogger("companion.app")
S = FlightState

# From the stop request to "everything we own has stopped": the hand-back (at most the core's
# SHUTDOWN_HOLD_TIMEOUT_S on a dead link), the joins and MAVSDK's teardown; the process exits right
# after, within the 2 s a stop may take (systemd's and the operator's expectation).
STOP_BUDGET_S = 1.5


class _ServiceStatus:
    """Observer: every state change to the service manager (READY=1, STATUS=...)."""

    def __init__(self, notifier: SdNotifier):
        self.notifier = notifier

    def on_state(self, old: str, new: str, reason: str, _t_s: float) -> None:
        self.notifier.send(*service.on_transition(old, new, reason))


class App(FlightApp):
    def __init__(self, profile, *, handle_signals: bool = True, notifier: SdNotifier | None = None, **kw):
        super().__init__(profile, **kw)
        self.handle_signals = handle_signals
        self.notifier = notifier if notifier is not None else SdNotifier()  # $NOTIFY_SOCKET, or off
        if self.notifier.enabled:
            self.add_observer(_ServiceStatus(self.notifier))
        self.last_tick_t_s = -math.inf  # the control loop's last tick (the systemd watchdog's health)
        self._stop_reason: str | None = None
        self._stop_event: asyncio.Event | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._threads_stop = threading.Event()
        self._threads: list = []
        self._tasks: dict[str, asyncio.Task] = {}
        self.stop_requested_t_s: float | None = None  # host-clock time of the first stop request
        self.left_running: list[str] = []  # threads still alive after the teardown (their join timed out)

    # ------------------------------------------------------------------ public API
    def request_stop(self, reason: str = "stop requested", t_s: float | None = None) -> None:
        """Thread- and signal-handler-safe: the loop hands back (if engaged) and ``run()`` returns.
        ``t_s``: when the request arrived (the host's monotonic clock, ``companion.clock.MONOTONIC``; default now)."""
        if self._stop_reason is None:
            self._stop_reason = reason
            self.stop_requested_t_s = _HOST.now() if t_s is None else t_s
        loop, ev = self._loop, self._stop_event
        if loop is not None and ev is not None and not loop.is_closed():
            loop.call_soon_threadsafe(ev.set)

    @property
    def stopping(self) -> bool:
        return self._stop_reason is not None

    async def run(self) -> int:
        self._loop = asyncio.get_running_loop()
        self._stop_event = asyncio.Event()
        if self._stop_reason is not None:
            self._stop_event.set()
        installed = []
        if self.handle_signals:
            for sig in (signal.SIGTERM, signal.SIGINT):
                try:
                    self._loop.add_signal_handler(sig, self.request_stop, signal.Signals(sig).name)
                    installed.append(sig)
                except (NotImplementedError, RuntimeError, ValueError):
                    pass
        code = 0
        try:
            log.info("connecting to %s", self.link.url)
            connect = asyncio.ensure_future(self._connect())
            stop_wait = asyncio.ensure_future(self._stop_event.wait())
            await asyncio.wait({connect, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
            stop_wait.cancel()
            if not connect.done():
                connect.cancel()
                self.handle(C.LinkFailed(f"stopped while connecting ({self._stop_reason})"))
                return 0
            try:
                hover = connect.result()
            except LinkError as e:
                log.error("%s", e)
                self.handle(C.LinkFailed(f"link error: {e}"))
                return 2
            if hover is None:
                return 2
            # Everything allocated so far (torch, numpy, MAVSDK, the test runner...) is permanent:
            # freezing it keeps full collections from scanning it (43-85 ms gen2 pauses measured
            # in a pytest process, enough to trip the 100 ms command watchdog).
            gc.collect()
            gc.freeze()
            self._start_threads()
            self._do(self.handle(C.LinkReady(hover_thrust_01=hover)))
            await self._control_loop()
        finally:
            await self._shutdown()
            for sig in installed:
                self._loop.remove_signal_handler(sig)
        return code

    async def _connect(self) -> float | None:
        """The link, then the hover thrust to fly (None: refused, a start-up error)."""
        await self.link.connect()
        return await self._hover_thrust()

    async def _hover_thrust(self) -> float | None:
        """PX4's MPC_THR_HOVER, or the profile's pin (resolve_hover_thrust decides); None: refused."""
        from companion.control.hover import resolve_hover_thrust

        value, why = await self.link.read_param_float("MPC_THR_HOVER")
        choice = resolve_hover_thrust(self.profile.controller, value, why)
        if choice.warning:
            log.warning("%s", choice.warning)
        if choice.value_01 is None:
            log.error("%s", choice.error)
            self.handle(C.LinkFailed(choice.error))
            return None
        log.info("hover thrust %.3f (%s)", choice.value_01,
                 "PX4's MPC_THR_HOVER" if choice.origin == "px4" else "pinned by the profile")
        return choice.value_01

    # ------------------------------------------------------------------ threads and the loop
    def _start_threads(self) -> None:
        wd = CommandWatchdog(self, self._threads_stop, self.notifier if self.notifier.enabled else None)
        self._threads = [wd.thread]
        wd.start()
        if self.camera is not None:
            self.camera.start()
            t = threading.Thread(target=self.stage.run_worker, args=(self.camera, self._threads_stop),
                                 name="companion-perception", daemon=True)
            self._threads.append(t)
            t.start()

    async def _control_loop(self) -> None:
        dt = 1.0 / self.profile.controller.rate_hz
        ticker = Ticker(self.clock, self.profile.controller.rate_hz, self._loop,
                        lambda: self._threads_stop.is_set() or self._stop_event.is_set())
        self._threads.insert(0, ticker.thread)
        ticker.start()
        stop_wait = asyncio.ensure_future(self._stop_event.wait())
        last = self.clock.now()
        c = self.counters
        try:
            while not self._stop_event.is_set() and self.state != S.DONE:
                tick_wait = asyncio.ensure_future(ticker.event.wait())
                await asyncio.wait({tick_wait, stop_wait}, return_when=asyncio.FIRST_COMPLETED)
                if not tick_wait.done():
                    tick_wait.cancel()
                    break
                ticker.event.clear()
                now = self.last_tick_t_s = self.clock.now()
                if now - last > 1.5 * dt:
                    c.overruns += 1
                    c.max_late_ms = max(c.max_late_ms, (now - last - dt) * 1e3)
                last = now
                try:
                    self._do(self.tick(now))
                except Exception:  # a bug in a tick must end in a hand-back, not a crash
                    log.exception("control tick failed")
                    self._do(self.handle(C.Fault("internal error in the control tick")))
                c.ticks += 1
        finally:
            stop_wait.cancel()

    # ------------------------------------------------------------------ the core's requests
    def _do(self, requests) -> None:
        for r in requests:
            if isinstance(r, C.StartOffboard):
                self._spawn("start", self.link.start_offboard(),
                            lambda res: C.OffboardResult(res.ok, res.reason, self.clock.now()))
            elif isinstance(r, C.CancelStart):
                t = self._tasks.pop("start", None)
                if t is not None and not t.done():
                    t.cancel()
            elif isinstance(r, C.Arm):
                self._spawn("arm", self.link.arm(), lambda res: C.ArmResult(res.ok, res.reason))
            elif isinstance(r, C.StopOffboard):
                self._spawn(f"hold-{r.purpose}", self.link.stop_offboard(timeout_s=r.timeout_s, then=r.then),
                            lambda res, p=r.purpose: C.HoldResult(res.ok, res.reason, p))
            elif isinstance(r, C.Finish):
                self.request_stop(r.reason)

    def _spawn(self, name: str, coro, to_event) -> None:
        async def run():
            res = await coro
            self._do(self.handle(to_event(res)))

        self._tasks[name] = asyncio.ensure_future(run())

    # ------------------------------------------------------------------ the way out
    def _left_s(self) -> float:
        t0 = self.stop_requested_t_s if self.stop_requested_t_s is not None else _HOST.now()
        return t0 + STOP_BUDGET_S - _HOST.now()

    async def _shutdown(self) -> None:
        reason = self._stop_reason or "shutdown"
        if self.stop_requested_t_s is None:
            self.stop_requested_t_s = _HOST.now()
        log.info("stopping: %s", reason)
        self.notifier.send(*service.on_stop(reason))
        handback = self._tasks.get("hold-handback")
        if handback is not None and not handback.done():  # its answer, while the budget allows
            try:
                await asyncio.wait_for(asyncio.shield(handback), max(0.0, self._left_s() - 0.5))
            except (asyncio.TimeoutError, Exception):
                pass
        self.drain()  # a watchdog trip, say, that no tick took
        for r in self.apply(self.core.shutdown(self.clock.now(), reason)):
            if isinstance(r, C.StopOffboard):  # awaited here: a dead link must not hold the exit up
                timeout = max(0.05, min(r.timeout_s or 1.0, self._left_s() - 0.4))
                res = await self.link.stop_offboard(timeout_s=timeout)
                self.handle(C.HoldResult(res.ok, res.reason, r.purpose))
        self.link.disable_commanding()
        for name in ("start", "arm"):
            t = self._tasks.get(name)
            if t is not None and not t.done():
                t.cancel()
        t_handback = _HOST.now()
        self._stop_threads()
        t_threads = _HOST.now()
        self.link.close(wait_s=max(0.05, self._left_s()))
        t_link = _HOST.now()
        self.left_running = [t.name for t in self._threads if t.is_alive()]
        if self.left_running:
            log.warning("still running after the stop budget: %s (the process ends without them)",
                        ", ".join(self.left_running))
        log.info("stopped %.3f s after the request (hand-back until %.3f s, threads joined %.3f s, MAVSDK %.3f s)",
                 t_link - self.stop_requested_t_s, t_handback - self.stop_requested_t_s,
                 t_threads - t_handback, t_link - t_threads)
        self.apply(self.core.finish(reason))

    def _stop_threads(self) -> None:
        """Stop and join what we started, in order: the ticker and the watchdog (they poll the stop
        flag every few ms), the perception worker (after its current frame), the camera."""
        self._threads_stop.set()
        for t in self._threads:
            t.join(timeout=max(0.0, self._left_s() - 0.2))
        if self.camera is not None:
            try:
                self.camera.close()
            except Exception as e:
                log.warning("camera close: %s", e)
