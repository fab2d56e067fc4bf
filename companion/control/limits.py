"""The last check before a setpoint leaves the app: finite, unit quaternion, tilt and thrust limits.

Every command the app sends passes through :func:`sanitize`; it never lets a non-finite value
through (returns None: the caller must fall back to a safe behaviour, never send).
"""

from __future__ import annotations

import math

import numpy as np

from companion.frames import quat_to_rot, rot_to_quat
from companion.messages import AttitudeThrust


def limit_tilt(q_frd_to_ned: np.ndarray, tilt_max_rad: float) -> np.ndarray:
    """Reduce the tilt of an attitude to ``tilt_max_rad`` keeping its heading (body x projection).

    Tilt is the angle between body z and world down.  The limited attitude rotates body z toward
    world down in the plane they span, so the direction of the tilt is kept.
    """
    R = quat_to_rot(q_frd_to_ned)
    z_b = R[:, 2]
    tilt = math.acos(max(-1.0, min(1.0, z_b[2])))
    if tilt <= tilt_max_rad:
        return q_frd_to_ned
    horiz = np.array([z_b[0], z_b[1], 0.0])
    n = np.linalg.norm(horiz)
    horiz = horiz / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
    z_new = math.sin(tilt_max_rad) * horiz + math.cos(tilt_max_rad) * np.array([0.0, 0.0, 1.0])
    # keep heading: body x as close as possible to the old one, orthogonal to z_new
    x_old = R[:, 0]
    x_new = x_old - np.dot(x_old, z_new) * z_new
    if np.linalg.norm(x_new) < 1e-6:
        x_new = np.cross(np.array([0.0, 1.0, 0.0]), z_new)
    x_new /= np.linalg.norm(x_new)
    y_new = np.cross(z_new, x_new)
    return rot_to_quat(np.column_stack([x_new, y_new, z_new]))


def sanitize(cmd: AttitudeThrust, thrust_min_01: float, thrust_max_01: float, tilt_max_deg: float) -> AttitudeThrust | None:
    """A command safe to send, or None if it cannot be made safe (non-finite input)."""
    q = np.asarray(cmd.q_frd_to_ned, dtype=float)
    if q.shape != (4,) or not np.all(np.isfinite(q)) or not math.isfinite(cmd.thrust_01):
        return None
    n = float(np.linalg.norm(q))
    if n < 1e-6:
        return None
    q = q / n
    q = limit_tilt(q, math.radians(tilt_max_deg))
    thrust = min(max(float(cmd.thrust_01), thrust_min_01), thrust_max_01)
    return AttitudeThrust(t_s=cmd.t_s, q_frd_to_ned=q, thrust_01=thrust, source=cmd.source, info=cmd.info)
