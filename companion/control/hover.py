"""HoverHold: the simplest honest command source — level attitude at a held heading, hover thrust.

Used (a) before OFFBOARD is granted (the setpoints PX4 needs streaming first), (b) as the LOST
level-out, and (c) as the whole controller when no visual controller is plugged in.  It does not
look at the target at all: the vehicle holds its attitude level and its collective thrust at the
profile's hover thrust (``controller.hover_thrust_01``, PX4's MPC_THR_HOVER), so it drifts with
the wind; PX4 holds position only after the hand-back (HOLD).

The hover thrust is known at connect (PX4's MPC_THR_HOVER, or the profile's pin):
:func:`resolve_hover_thrust` decides which one flies (pure); :meth:`HoverHold.set_hover_thrust`
takes it.  A HoverHold without one refuses to step (the flight core never steps it before the link
is up).

Frames: the output ``q_frd_to_ned`` is FRD->NED, roll = pitch = 0, yaw = the heading of the first
IMU sample after :meth:`reset` (held, so it never chases a drifting heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from companion.config import ControllerConfig
from companion.frames import euler_zyx_from_quat, quat_from_euler_zyx
from companion.messages import AttitudeThrust, ImuSample, TargetEstimate


HOVER_MISMATCH_WARN = 0.05  # pinned vs PX4's MPC_THR_HOVER: warn beyond this difference


@dataclass(frozen=True)
class HoverChoice:
    value_01: float | None  # None: do not fly (``error`` says why)
    origin: str  # "px4" | "profile"
    warning: str = ""
    error: str = ""


def resolve_hover_thrust(cfg: ControllerConfig, px4_value: float | None, px4_error: str = "") -> HoverChoice:
    """The hover thrust to fly: the profile's pin if set (a warning when PX4's differs by more than
    :data:`HOVER_MISMATCH_WARN`, or could not be read), else PX4's MPC_THR_HOVER; unpinned and
    unreadable or outside (thrust_min_01, thrust_max_01): none (``error``)."""
    lo, hi = cfg.thrust_min_01, cfg.thrust_max_01
    ok = px4_value is not None and math.isfinite(px4_value) and lo < px4_value < hi
    if cfg.hover_thrust_01 is not None:
        pinned = float(cfg.hover_thrust_01)
        if px4_value is None:
            return HoverChoice(pinned, "profile", f"PX4's MPC_THR_HOVER could not be read ({px4_error or 'no value'}): "
                                                  f"flying the profile's controller.hover_thrust_01 = {pinned:g}")
        if abs(px4_value - pinned) > HOVER_MISMATCH_WARN:
            return HoverChoice(pinned, "profile", f"controller.hover_thrust_01 = {pinned:g} pinned by the profile, but "
                                                  f"PX4's MPC_THR_HOVER is {px4_value:.3f}: flying the profile's")
        return HoverChoice(pinned, "profile")
    if px4_value is None:
        return HoverChoice(None, "px4", error=f"cannot read MPC_THR_HOVER from PX4 ({px4_error or 'no value'}); "
                                              "pin controller.hover_thrust_01 in the profile to fly without it")
    if not ok:
        return HoverChoice(None, "px4", error=f"PX4's MPC_THR_HOVER = {px4_value!r} lies outside the profile's "
                                              f"thrust range ({lo:g}, {hi:g})")
    return HoverChoice(float(px4_value), "px4")


class HoverHold:
    """Implements :class:`companion.protocols.CommandSource`."""

    def __init__(self, cfg: ControllerConfig, source: str = "hover"):
        self.hover_thrust_01 = None if cfg.hover_thrust_01 is None else float(cfg.hover_thrust_01)
        self.source = source
        self._yaw_rad: float | None = None

    def set_hover_thrust(self, value_01: float) -> None:
        self.hover_thrust_01 = float(value_01)

    def reset(self) -> None:
        self._yaw_rad = None

    def step(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust:
        if self.hover_thrust_01 is None:
            raise RuntimeError("no hover thrust (PX4's MPC_THR_HOVER not read, none pinned)")
        if self._yaw_rad is None:
            yaw = euler_zyx_from_quat(imu.q_frd_to_ned)[2]
            self._yaw_rad = yaw if math.isfinite(yaw) else 0.0
        q = quat_from_euler_zyx(0.0, 0.0, self._yaw_rad)
        return AttitudeThrust(t_s=t_s, q_frd_to_ned=q, thrust_01=self.hover_thrust_01, source=self.source,
                              info={"yaw_hold_rad": self._yaw_rad})
