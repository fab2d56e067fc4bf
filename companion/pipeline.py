"""The one way to assemble the app: camera -> perception -> tracker -> command source -> app.

``build_app(profile, camera=..., prompt=...)`` takes an opened
:class:`~companion.protocols.CameraSource` (``companion run`` opens a device / file / folder with
:func:`companion.io.camera.open_camera`, or the simulator's frame link; the lockstep simulator
passes none and feeds frames itself), builds the detector (``companion.perception.build_perception``),
the tracker (``companion.tracking.Tracker``) and the visual controller
(``companion.control.VisualController``).  With no camera there is no target to see: no perception
or tracker, and the command source is :class:`HoverHold` (named as what it is).  If the visual
controller module is absent, HoverHold flies instead and the log says so loudly.  Every start-up
problem raises :class:`StartupError` with a message for the operator (``companion run`` prints it
and exits 2, never a traceback).
"""

from __future__ import annotations

import logging

from companion.config import Profile

log = logging.getLogger("companion.pipeline")


class StartupError(Exception):
    """The app cannot start as configured (bad camera, bad weights, bad prompt...)."""


def _command_source(profile: Profile, camera_model, have_target_pipeline: bool):
    from companion.control.hover import HoverHold

    if not have_target_pipeline:
        log.warning("no camera: the command source is HoverHold (level at hover thrust; no target following)")
        return HoverHold(profile.controller)
    try:
        from companion.control.visual_controller import VisualController
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("companion.control"):
            log.error("!!! companion.control.visual_controller is not installed: HoverHold flies instead "
                      "(level, hover thrust, NO target following) !!!")
            return HoverHold(profile.controller)
        raise
    return VisualController(profile.controller, camera_model)


def build_parts(profile: Profile, *, camera=None):
    """(perception, tracker, command source) for ``profile``; with ``camera=None`` there is no target
    to see: no perception or tracker, the command source is :class:`HoverHold`.  Raises
    :class:`StartupError`."""
    from companion.frames import PinholeCamera

    cam_model = PinholeCamera.from_config(profile.camera)
    perception = tracker = None
    if camera is not None:
        try:
            from companion.perception import PerceptionError, build_perception
        except ImportError as e:
            raise StartupError(f"perception is not installed: {e}") from None
        try:
            perception = build_perception(profile)
        except PerceptionError as e:
            raise StartupError(f"perception ({profile.perception.backend}): {e}") from None
        except (OSError, RuntimeError, ValueError) as e:
            raise StartupError(f"perception ({profile.perception.backend}) failed to load: {e}") from None
        from companion.tracking import Tracker
        from companion.tracking.template import TemplateError

        try:
            tracker = Tracker(profile.tracker, cam_model)
        except TemplateError as e:
            raise StartupError(f"tracker template layer ({profile.tracker.template_backend}): {e}") from None
    return perception, tracker, _command_source(profile, cam_model, camera is not None)


def build_app(profile: Profile, *, camera=None, prompt: str | None = None, connect_url: str | None = None,
              inbox=None, observers=(), handle_signals: bool = True, link=None, clock=None, app_class=None):
    """The app with real stages around ``camera`` (a :class:`~companion.protocols.CameraSource`, or
    None: no target to see).  ``app_class``: :class:`companion.app.App` (the real-time supervisor,
    default) or :class:`companion.app.FlightApp` (driven by the lockstep simulator, with its own
    ``link`` and ``clock``).  Raises :class:`StartupError` (the camera is closed then)."""
    from companion.app import App
    from companion.io.prompt import PromptInbox, parse_prompt_arg

    if connect_url:
        try:
            profile = profile.with_overrides({"link.connect_url": connect_url})
        except Exception as e:
            raise StartupError(f"--connect {connect_url!r}: {e}") from None
    inbox = inbox or PromptInbox((profile.camera.width_px, profile.camera.height_px))
    try:
        if prompt:
            try:
                inbox.put(parse_prompt_arg(prompt))
            except ValueError as e:
                raise StartupError(str(e)) from None
        perception, tracker, source = build_parts(profile, camera=camera)
    except StartupError:
        if camera is not None:
            camera.close()
        raise
    log.info("pipeline: camera=%s perception=%s tracker=%s command=%s", getattr(camera, "name", type(camera).__name__)
             if camera is not None else "none", getattr(perception, "name", None),
             type(tracker).__name__ if tracker else None, type(source).__name__)
    cls = app_class or App
    kw = {"handle_signals": handle_signals} if issubclass(cls, App) else {}
    return cls(profile, command_source=source, camera=camera, perception=perception, tracker=tracker,
               inbox=inbox, observers=observers, link=link, clock=clock, **kw)
