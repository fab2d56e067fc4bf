"""`companion run --profile indoor|FILE [--connect URL] [--camera SRC] [--prompt X,Y]`: the service.

Exit codes: 0 after a clean stop (SIGTERM / SIGINT / done), 2 when it cannot start (bad profile,
camera, weights, prompt, no autopilot) with a one-line reason on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import sys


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


def run(args: argparse.Namespace) -> int:
    import asyncio
    import logging

    from companion.config import ProfileError, load_profile

    log = logging.getLogger("companion.run")
    if not logging.getLogger().handlers or logging.getLogger().level > logging.INFO:
        logging.getLogger("companion").setLevel(logging.INFO)
        if not logging.getLogger().handlers:
            logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        profile = load_profile(args.profile)
    except ProfileError as e:
        for line in e.lines():
            print(line, file=sys.stderr)
        return 2
    from companion.pipeline import StartupError, build_app

    try:
        camera = open_camera_source(profile.camera.source if args.camera is None else args.camera, profile.camera)
        app = build_app(profile, camera=camera, prompt=args.prompt, connect_url=args.connect)
    except StartupError as e:
        print(f"companion run: {e}", file=sys.stderr)
        return 2

    async def main() -> int:
        if args.no_operator and not (args.record or app.profile.record.enabled):
            return await app.run()
        try:
            from companion.operator import attach_operator
        except ImportError:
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
