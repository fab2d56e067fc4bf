"""The operator's side of the app: the live view + JSON API server, and the flight recorder.

Wiring into the app (two lines where the app is built and run)::

    op = attach_operator(app, profile, record_dir=args.record)   # before app.run(): observers, recorder
    async with op:                                               # serves the live view while the app runs
        code = await app.run()

``attach_operator`` registers the :class:`~companion.operator.liveview.LiveView` and (when
``--record DIR`` or ``profile.record.enabled``) the :class:`~companion.operator.recorder.Recorder`
as observers, and wraps ``app.tracker`` in :class:`~companion.operator.tap.RecordingTracker` so that
a replay re-issues the live tracker's calls exactly.  ``async with op`` starts the HTTP server
(``profile.prompt``; skipped when ``prompt.liveview_enabled`` is false) and, on exit, stops it and
closes the recorder (drain + fsync).  A server that cannot bind is logged and the app flies on: it
still takes ``--prompt``.
"""

from __future__ import annotations

import logging
from typing import Any

log = logging.getLogger(__name__)


class InboxCommands:
    """OperatorCommands on the app's PromptInbox (its own validation raises ValueError -> 422)."""

    def __init__(self, inbox):
        self.inbox = inbox

    def prompt_point(self, x_px: float, y_px: float) -> None:
        from companion.io.prompt import PointPrompt

        self.inbox.put(PointPrompt(x_px, y_px))

    def prompt_box(self, box_xywh_px) -> None:
        from companion.io.prompt import BoxPrompt

        self.inbox.put(BoxPrompt(tuple(box_xywh_px)))

    def release(self) -> None:
        from companion.io.prompt import Release

        self.inbox.put(Release())


def snapshot_status(app) -> dict[str, Any]:
    s = app.snapshot()
    return {"flight_state": s.flight_state, "track_state": s.track_state, "offboard_active": s.offboard_active,
            "armed": s.armed, "link_ok": s.link_ok, "flight_mode": s.flight_mode, "last_reason": s.last_reason,
            "counters": s.counters}


class Operator:
    """What ``attach_operator`` returns: ``async with`` it around ``app.run()``."""

    def __init__(self, app, profile, recorder=None):
        from companion.operator.liveview import LiveView

        self.app, self.profile, self.recorder = app, profile, recorder
        p = profile.prompt
        self.liveview = LiveView(p.liveview_max_fps, p.liveview_jpeg_quality)
        self.server = None

    def frame_size(self) -> tuple[int, int]:
        wh = self.liveview.frame_size_wh()
        if wh:
            return wh
        inbox_wh = getattr(getattr(self.app, "inbox", None), "frame_size_wh_px", None)
        return inbox_wh or (self.profile.camera.width_px, self.profile.camera.height_px)

    async def start(self) -> None:
        from companion.operator.server import OperatorServer

        if not self.profile.prompt.liveview_enabled:
            return
        hook = None
        if self.recorder is not None:
            hook = self.recorder.on_prompt
        self.server = OperatorServer(self.profile.prompt, InboxCommands(self.app.inbox), self.liveview,
                                     frame_size_fn=self.frame_size, status_fn=lambda: snapshot_status(self.app),
                                     on_accepted=hook)
        try:
            await self.server.start()
        except OSError as e:
            log.error("operator server cannot bind %s:%d: %s (live view off; --prompt still works)",
                      self.profile.prompt.host, self.profile.prompt.port, e)
            self.server = None

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop()
            self.server = None
        if self.recorder is not None:
            self.recorder.close()

    async def __aenter__(self) -> "Operator":
        await self.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.stop()


def attach_operator(app, profile, record_dir: str | None = None, *, argv: list[str] | None = None) -> Operator:
    """Register the live view and (if asked) the recorder on ``app``; see the module docstring.
    Raises :class:`~companion.operator.recorder.RecorderError` when the recording cannot start."""
    from companion.operator.recorder import Recorder
    from companion.operator.tap import RecordingTracker

    recorder = None
    if record_dir or profile.record.enabled:
        recorder = Recorder.for_profile(profile, record_dir, argv=argv).start()
        app.add_observer(recorder)
        if getattr(app, "tracker", None) is not None and not isinstance(app.tracker, RecordingTracker):
            app.tracker = RecordingTracker(app.tracker, recorder)
    op = Operator(app, profile, recorder)
    app.add_observer(op.liveview)
    return op
