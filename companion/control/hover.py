"""HoverHold: the simplest honest command source — level attitude at a held heading, hover thrust.

Used (a) before OFFBOARD is granted (the setpoints PX4 needs streaming first), (b) as the LOST
level-out, and (c) as the whole controller when no visual controller is plugged in.  It does not
look at the target at all: the vehicle holds its attitude level and its collective thrust at the
profile's hover thrust (``controller.hover_thrust_01``, PX4's MPC_THR_HOVER), so it drifts with
the wind; PX4 holds position only after the hand-back (HOLD).

Frames: the output ``q_frd_to_ned`` is FRD->NED, roll = pitch = 0, yaw = the heading of the first
IMU sample after :meth:`reset` (held, so it never chases a drifting heading).
"""

from __future__ import annotations

import math

from companion.config import ControllerConfig
from companion.frames import euler_zyx_from_quat, quat_from_euler_zyx
from companion.messages import AttitudeThrust, ImuSample, TargetEstimate


class HoverHold:
    """Implements :class:`companion.protocols.CommandSource`."""

    def __init__(self, cfg: ControllerConfig, source: str = "hover"):
        self.hover_thrust_01 = float(cfg.hover_thrust_01)
        self.source = source
        self._yaw_rad: float | None = None

    def reset(self) -> None:
        self._yaw_rad = None

    def step(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust:
        if self._yaw_rad is None:
            yaw = euler_zyx_from_quat(imu.q_frd_to_ned)[2]
            self._yaw_rad = yaw if math.isfinite(yaw) else 0.0
        q = quat_from_euler_zyx(0.0, 0.0, self._yaw_rad)
        return AttitudeThrust(t_s=t_s, q_frd_to_ned=q, thrust_01=self.hover_thrust_01, source=self.source,
                              info={"yaw_hold_rad": self._yaw_rad})
