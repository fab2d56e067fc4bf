"""`companion run --profile indoor|FILE [--connect URL] [--camera SRC] [--prompt X,Y]`: the service.

Exit codes: 0 after a clean stop (SIGTERM / SIGINT / done), 2 when it cannot start (bad profile,
camera, weights, prompt, no autopilot) with a one-line reason on stderr, never a traceback.

A stop (SIGTERM / SIGINT) is clean in every phase and ends the process within 2 s: during the
start-up (profile, camera, torch, weights) it abandons the start (the process ends, exit 0: nothing is
connected or armed yet); once the app exists it becomes
:meth:`companion.app.App.request_stop` (hand back, join our threads, destroy MAVSDK); a second
signal while stopping changes nothing.  The handler is installed once for the whole life of the
process (``loop.add_signal_handler``'s removal would restore the default action, which kills the
process, for a window in which a second signal can arrive).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time

log = logging.getLogger("companion.run")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="fly: connect to PX4 and follow the prompted target")
    p.add_argument("--profile", default="indoor", metavar="NAME|FILE", help="indoor, outdoor or a TOML file")
    p.add_argument("--connect", default=None, metavar="URL", help="override link.connect_url (udpin://, udpout://, serial://)")
    p.add_argument("--camera", default=None, metavar="SRC",
                   help="override camera.source: /dev/videoN, gst:..., a video file, an image folder, sim://HOST:PORT, none")
    p.add_argument("--prompt", default=None, metavar="X,Y", help="select the target at this pixel (or X,Y,W,H box) at start")
    p.add_argument("--record", default=None, metavar="DIR", help="record frames + telemetry + commands to DIR")
    p.add_argument("--no-operator", action="store_true", help="no live view / JSON API server")
    p.set_defaults(func=run)


NO_CAMERA = ("none", "off", "")


def open_camera_source(source: str, cfg):
    """The CameraSource for ``--camera`` / ``camera.source`` (None for "none"); StartupError if not.
    ``sim://HOST:PORT`` is the simulator's frame link, everything else :func:`companion.io.camera.open_camera`."""
    from companion.io.camera import CameraError, open_camera
    from companion.pipeline import StartupError

    s = str(source).strip()
    if s.lower() in NO_CAMERA:
        return None
    if s == "sim" or s.startswith("sim://"):
        host, _, port = s[len("sim://"):].rpartition(":")
        if not host or not port.isdigit():
            raise StartupError(f"camera {s!r}: expected sim://HOST:PORT (companion sim sets it)")
        from companion.sim.render.frame_link import SimCameraClient

        return SimCameraClient(host, int(port), cfg)
    try:
        return open_camera(s, cfg)
    except CameraError as e:
        raise StartupError(f"camera {s!r}: {e}") from None


class StopSignals:
    """SIGTERM / SIGINT for ``companion run``.  The handler only records and forwards (no logging,
    no I/O: it may interrupt the main thread anywhere, even inside a write to stderr)."""

    def __init__(self):
        self.app = None
        self.phase = "starting"  # -> "flying" (the app exists) -> "stopping" (app.run returned)
        self.name: str | None = None
        self.t_s: float | None = None  # time.monotonic() of the first signal

    def install(self) -> None:
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)

    def wake_loop(self, loop) -> None:
        """Make a signal wake ``loop`` at once.  The kernel may deliver it to any thread (MAVSDK's,
        torch's); Python then runs the handler only when the main thread next runs bytecode, and
        a main thread asleep in the selector (connecting: no timer for seconds) would not (a 1-4 s
        delay measured).  CPython's signal wakeup fd is written from whichever thread got it: the
        loop watches it, as ``loop.add_signal_handler`` does for its own handlers."""
        import socket

        r, w = socket.socketpair()
        r.setblocking(False)
        w.setblocking(False)
        self._wake = (r, w)  # kept open for the life of the process

        def drain() -> None:
            try:
                while r.recv(4096):
                    pass
            except (BlockingIOError, InterruptedError):
                pass

        loop.add_reader(r.fileno(), drain)
        signal.set_wakeup_fd(w.fileno(), warn_on_full_buffer=False)

    def _handle(self, signum, _frame) -> None:
        if self.t_s is None:
            self.name, self.t_s = signal.Signals(signum).name, time.monotonic()
        if self.phase == "starting":
            self._end_start_up()
        if self.phase == "flying" and self.app is not None:
            self.app.request_stop(self.name, t_s=self.t_s)

    def exit_line(self, code: int) -> str:
        """The last line of a stopped run (tests/stop_stress.py parses it: the signal's arrival on
        this process's CLOCK_MONOTONIC)."""
        return (f"exit {code}: {time.monotonic() - self.t_s:.3f} s after {self.name}"
                f" (received at monotonic {self.t_s:.6f})")

    def _end_start_up(self) -> None:
        """A stop before the app exists: nothing is connected, armed or recording yet (the camera,
        if open, is a file descriptor the kernel closes), so the start-up is abandoned by ending
        the process here, exit 0.  One line straight to fd 2 (the handler may have interrupted a
        write on ``sys.stderr``; ``logging``'s lock may be held by the code it interrupted)."""
        stamp = time.strftime("%Y-%m-%d %H:%M:%S")
        msg = (f"{stamp} INFO companion.run: {self.name} during start-up: not starting\n"
               f"{stamp} INFO companion.run: {self.exit_line(0)}\n")
        try:
            os.write(2, msg.encode())
        except OSError:
            pass
        os._exit(0)


def end_process(code: int, stop: StopSignals) -> None:
    """Flush everything, then end the process with ``code`` at once.

    Everything we own is stopped and flushed by now (hand-back, threads joined within the stop
    budget, MAVSDK destroyed, the recording closed).  What is left are threads we cannot join
    in time or do not own: a perception pass in torch longer than the budget, torch's and MAVSDK's
    native threads.  Interpreter finalization would stop a daemon thread that is inside C++ by
    unwinding it (pthread_exit), which aborts the process ("terminate called without an active
    exception", SIGABRT: pytorch#38228, CPython gh-87135) -- a failed unit and a core dump under
    systemd.  ``os._exit`` skips finalization; nothing of ours needs it."""
    if stop.t_s is not None:
        log.info("%s", stop.exit_line(code))
    for h in logging.getLogger().handlers + log.handlers:
        try:
            h.flush()
        except Exception:
            pass
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:
            pass
    os._exit(code)


def run(args: argparse.Namespace) -> int:
    if not logging.getLogger().handlers or logging.getLogger().level > logging.INFO:
        logging.getLogger("companion").setLevel(logging.INFO)
        if not logging.getLogger().handlers:
            logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    stop = StopSignals()
    stop.install()
    log.info("starting (pid %d)", os.getpid())
    code = _start_and_fly(args, stop)
    stop.phase = "stopping"
    end_process(code, stop)
    return code  # not reached


def _import_operator():
    """``attach_operator`` with every module the live view and the recorder start with (the server,
    the recorder, the tracker tap) imported, or None when the operator package is missing.  Imported
    during start-up: a stop then ends the process at once, while a stop after ``build_app`` counts
    against the app's 2 s budget (a 3 s import at a load of 10 once overran it)."""
    try:
        from companion.operator import attach_operator
        from companion.operator import recorder, server, tap  # noqa: F401  (attach_operator's lazy imports)
        import cv2  # noqa: F401  (the live view's and the recorder's JPEG; no camera may have imported it)
        import mcap.writer  # noqa: F401  (the recording's file)
    except ImportError:
        return None
    return attach_operator


def _start_and_fly(args: argparse.Namespace, stop: StopSignals) -> int:
    import asyncio

    from companion.config import ProfileError, load_profile

    try:
        profile = load_profile(args.profile)
    except ProfileError as e:
        for line in e.lines():
            print(line, file=sys.stderr)
        return 2
    from companion.pipeline import StartupError, build_app

    # here, where a stop simply ends the process (not the app's budget); not at all when nothing uses it
    operator_wanted = not args.no_operator or bool(args.record or profile.record.enabled)
    attach_operator = _import_operator() if operator_wanted else None
    try:
        camera = open_camera_source(profile.camera.source if args.camera is None else args.camera, profile.camera)
        app = build_app(profile, camera=camera, prompt=args.prompt, connect_url=args.connect, handle_signals=False)
    except StartupError as e:
        print(f"companion run: {e}", file=sys.stderr)
        return 2
    stop.app, stop.phase = app, "flying"
    if stop.t_s is not None:  # a signal between build_app's return and the line above
        app.request_stop(stop.name, t_s=stop.t_s)

    async def main() -> int:
        stop.wake_loop(asyncio.get_running_loop())
        if args.no_operator and not (args.record or app.profile.record.enabled):
            return await app.run()
        if attach_operator is None:
            log.warning("operator package missing: no live view (--prompt still works)")
            return await app.run()
        try:
            # --no-operator drops the live view / JSON API, never a requested recording.
            prof = app.profile.with_overrides({"prompt.liveview_enabled": False}) if args.no_operator else app.profile
            op = attach_operator(app, prof, record_dir=args.record, argv=sys.argv)
        except Exception as e:  # RecorderError and friends: a start-up error
            print(f"companion run: recording: {e}", file=sys.stderr)
            app.link.close()
            return 2
        async with op:
            return await app.run()

    return asyncio.run(main())
