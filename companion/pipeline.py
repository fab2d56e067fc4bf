"""Assemble the real pipeline by name: camera -> perception -> tracker -> command source -> App.

``build_app(profile, camera_source=..., prompt=...)`` opens the profile's camera
(:func:`companion.io.camera.open_camera`), builds the detector
(``companion.perception.build_perception``), the tracker (``companion.tracking.Tracker``) and the
visual controller (``companion.control.VisualController``).  With ``camera_source="none"`` there is
no target to see: no perception or tracker, and the command source is :class:`HoverHold` (named
as what it is).  If the visual controller module is absent, HoverHold flies instead and the log
says so loudly.  Every start-up problem raises :class:`StartupError` with a message for the
operator (``companion run`` prints it and exits 2, never a traceback).
"""

from __future__ import annotations

import logging

from companion.config import Profile

log = logging.getLogger("companion.pipeline")

NO_CAMERA = ("none", "off", "")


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


def build_app(profile: Profile, *, camera_source: str | None = None, prompt: str | None = None,
              connect_url: str | None = None, inbox=None, observers=(), handle_signals: bool = True):
    """The App with real stages.  Raises :class:`StartupError`."""
    from companion.app import App
    from companion.frames import PinholeCamera
    from companion.io.prompt import PromptInbox, parse_prompt_arg

    if connect_url:
        try:
            profile = profile.with_overrides({"link.connect_url": connect_url})
        except Exception as e:
            raise StartupError(f"--connect {connect_url!r}: {e}") from None
    src = profile.camera.source if camera_source is None else camera_source
    cam_model = PinholeCamera.from_config(profile.camera)
    inbox = inbox or PromptInbox((profile.camera.width_px, profile.camera.height_px))
    if prompt:
        try:
            inbox.put(parse_prompt_arg(prompt))
        except ValueError as e:
            raise StartupError(str(e)) from None
    camera = perception = tracker = None
    if str(src).strip().lower() not in NO_CAMERA:
        from companion.io.camera import CameraError, open_camera

        try:
            camera = open_camera(str(src), profile.camera)
        except CameraError as e:
            raise StartupError(f"camera {src!r}: {e}") from None
        try:
            from companion.perception import PerceptionError, build_perception
        except ImportError as e:
            raise StartupError(f"perception is not installed: {e}") from None
        try:
            perception = build_perception(profile)
        except PerceptionError as e:
            camera.close()
            raise StartupError(f"perception ({profile.perception.backend}): {e}") from None
        except (OSError, RuntimeError, ValueError) as e:
            camera.close()
            raise StartupError(f"perception ({profile.perception.backend}) failed to load: {e}") from None
        from companion.tracking import Tracker

        tracker = Tracker(profile.tracker, cam_model)
    source = _command_source(profile, cam_model, camera is not None)
    log.info("pipeline: camera=%s perception=%s tracker=%s command=%s", src if camera else "none",
             getattr(perception, "name", None), type(tracker).__name__ if tracker else None, type(source).__name__)
    return App(profile, command_source=source, camera=camera, perception=perception, tracker=tracker,
               inbox=inbox, observers=observers, handle_signals=handle_signals)
