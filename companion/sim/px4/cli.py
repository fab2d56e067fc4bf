"""Command line of the mock PX4 (``python -m companion.sim.px4 ...``): flags -> MockPx4.

The protocol and the control channel are documented in :mod:`companion.sim.px4.mavlink_peer`.
``--vehicle point-mass`` (default: :mod:`companion.sim.vehicle.point_mass`, no rotorpy needed),
``rotorpy`` (:mod:`companion.sim.vehicle.rotorpy_body`) or ``module:factory`` where
``factory(options: dict) -> Vehicle`` (options: mass_kg, hover_thrust_01, position_ned_m, yaw_rad,
physics_dt_s, profile, plus every ``--vehicle-opt K=V``); ``--extension module:function``
(repeatable) where ``function(mock: MockPx4, options: dict)`` may call ``mock.add_hook`` and may
return a hook (options from ``--ext-opt K=V``, values parsed as JSON when they parse).
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import time

from companion.sim.px4.emulator import MODES
from companion.sim.px4.mavlink_peer import DEFAULT_RATES_HZ, FAILSAFE_MODES, MockOptions, MockPx4


def _kv(items: list[str]) -> dict:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"mock_px4: expected KEY=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def _load(spec: str):
    mod, _, fn = spec.partition(":")
    if not fn:
        raise SystemExit(f"mock_px4: {spec!r}: expected module:function")
    return getattr(importlib.import_module(mod), fn)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m companion.sim.px4",
                                description="The PX4 emulation over MAVLink (a mock PX4 for the real app).")
    p.add_argument("--mavlink", default="udpout:127.0.0.1:14540", help="pymavlink URL: udpout:HOST:PORT (to a MAVSDK udpin) or udpin:HOST:PORT")
    p.add_argument("--control-port", type=int, default=0)
    p.add_argument("--log", default=None, help="JSON-lines log of setpoints, modes and commands")
    p.add_argument("--profile", default=None, help="take sim.* (noise, physics dt, offboard loss, the airframe's hover thrust = MPC_THR_HOVER) and controller.mass_kg from this profile")
    p.add_argument("--offboard-loss-timeout", type=float, default=None, help="COM_OF_LOSS_T, s (default 1.0 or the profile's)")
    p.add_argument("--offboard-loss-action", choices=sorted(FAILSAFE_MODES), default=None)
    p.add_argument("--start-mode", default="POSCTL", choices=sorted(MODES))
    p.add_argument("--on-ground", action="store_true", help="start disarmed on the ground (default: armed, hovering)")
    p.add_argument("--altitude", type=float, default=2.0, help="start altitude above ground, m")
    p.add_argument("--rate", action="append", default=[], metavar="MSG=HZ", help="default stream rates, e.g. ATTITUDE=100")
    p.add_argument("--noise", action=argparse.BooleanOptionalAction, default=None, help="sensor noise (default: on with --profile)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--vehicle", default="point-mass", help="point-mass | rotorpy | module:factory")
    p.add_argument("--vehicle-opt", action="append", default=[], metavar="K=V")
    p.add_argument("--extension", action="append", default=[], metavar="module:function")
    p.add_argument("--ext-opt", action="append", default=[], metavar="K=V")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    profile = None
    if args.profile:
        from companion.config import ProfileError, load_profile
        try:
            profile = load_profile(args.profile)
        except ProfileError as e:
            print("\n".join(e.lines()), file=sys.stderr)
            return 2
    opt = MockOptions(mavlink_url=args.mavlink, control_port=args.control_port, log_path=args.log,
                      start_mode=args.start_mode, start_armed=not args.on_ground, seed=args.seed)
    noise = args.noise if args.noise is not None else profile is not None
    if profile is not None:
        opt.offboard_loss_timeout_s = profile.sim.offboard_loss_timeout_s
        opt.offboard_loss_action = profile.sim.offboard_loss_action
        opt.physics_dt_s = profile.sim.physics_dt_s
        if noise:
            opt.gyro_noise_radps = profile.sim.gyro_noise_radps
            opt.accel_noise_mps2 = profile.sim.accel_noise_mps2
            opt.attitude_noise_rad = profile.sim.attitude_noise_rad
    if args.offboard_loss_timeout is not None:
        opt.offboard_loss_timeout_s = args.offboard_loss_timeout
    if args.offboard_loss_action is not None:
        opt.offboard_loss_action = args.offboard_loss_action
    for k, v in _kv(args.rate).items():
        if k.upper() not in DEFAULT_RATES_HZ:
            raise SystemExit(f"mock_px4: --rate {k}: known streams {sorted(DEFAULT_RATES_HZ)}")
        opt.rates_hz[k.upper()] = float(v)
    vopts = {"mass_kg": profile.controller.mass_kg if profile else 1.3,
             "hover_thrust_01": profile.sim.hover_thrust_01 if profile else 0.5,
             "position_ned_m": [0.0, 0.0, 0.0 if args.on_ground else -abs(args.altitude)],
             "yaw_rad": 0.0, "physics_dt_s": opt.physics_dt_s, "profile": profile, "t_s": time.monotonic()}
    vopts.update(_kv(args.vehicle_opt))
    factory = {"point-mass": "companion.sim.vehicle.point_mass:make",
               "rotorpy": "companion.sim.vehicle.rotorpy_body:make"}.get(args.vehicle, args.vehicle)
    vehicle = _load(factory)(vopts)
    mock = MockPx4(vehicle, (), opt)
    ext_opts = _kv(args.ext_opt)
    ext_opts.setdefault("profile", profile)
    for spec in args.extension:
        hook = _load(spec)(mock, ext_opts)
        if callable(hook):
            mock.add_hook(hook)
    signal.signal(signal.SIGTERM, lambda *_: mock.stop())
    signal.signal(signal.SIGINT, lambda *_: mock.stop())
    print(json.dumps({"ready": True, "control_port": mock.control_port, "pid": os.getpid()}), flush=True)
    mock.run()
    return 0


