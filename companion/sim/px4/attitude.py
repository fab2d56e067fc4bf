"""PX4's multicopter attitude controller (AttitudeControl.cpp), as the emulation runs it.

Reduced (tilt-first) attitude, yaw de-weighted by ``MC_YAW_WEIGHT``, rate setpoint
``2 sign(qe_w) imag(qe) * P`` per axis, clipped to the rate limits.  Quaternions [w, x, y, z]
FRD -> NED, rates body FRD rad/s.  The rate loop itself (PX4's PID, about 20 ms) is the
vehicle's first-order response (:mod:`companion.sim.vehicle`).
"""

from __future__ import annotations

import math

import numpy as np

from companion.frames import quat_conj, quat_mul, quat_to_rot

# PX4 defaults (release parameters; px4.md), the values of companion.sim.px4.params.
MC_ROLL_P = 6.5
MC_PITCH_P = 6.5
MC_YAW_P = 2.8
MC_YAW_WEIGHT = 0.4
RATE_MAX_RADPS = np.radians([220.0, 220.0, 200.0])


def quat_between(src: np.ndarray, dst: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """Shortest rotation taking vector src to dst (matrix::Quaternion(src, dst) in PX4)."""
    cr = np.cross(src, dst)
    dt = float(np.dot(src, dst))
    if np.linalg.norm(cr) < eps and dt < 0:
        a = np.abs(src)
        axis = np.eye(3)[int(np.argmin(a))]
        cr = np.cross(src, axis)
        q = np.array([0.0, *cr])
    else:
        q = np.array([dt + math.sqrt(np.dot(src, src) * np.dot(dst, dst)), *cr])
    return q / np.linalg.norm(q)


def _qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


def _ez(q):
    """Third column of the rotation matrix of q (normalised first, as quat_to_rot does)."""
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = q[0] / n, q[1] / n, q[2] / n, q[3] / n
    return (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))


def px4_rate_setpoint(q: np.ndarray, q_sp: np.ndarray, gains=(MC_ROLL_P, MC_PITCH_P, MC_YAW_P),
                      yaw_weight: float = MC_YAW_WEIGHT, rate_max=RATE_MAX_RADPS) -> np.ndarray:
    """PX4 AttitudeControl::update: body-rate setpoint (FRD, rad/s) from attitude q to setpoint q_sp.

    Plain float arithmetic (it runs at every physics step): the same steps as
    :func:`quat_between` and the ``quat_*`` helpers of :mod:`companion.frames`."""
    q = tuple(float(v) for v in q)
    qd = tuple(float(v) for v in q_sp)
    sx, sy, sz = _ez(q)
    dx, dy, dz = _ez(qd)
    cr = (sy * dz - sz * dy, sz * dx - sx * dz, sx * dy - sy * dx)
    dt = sx * dx + sy * dy + sz * dz
    if math.sqrt(cr[0] ** 2 + cr[1] ** 2 + cr[2] ** 2) < 1e-5 and dt < 0:
        qr = tuple(quat_between(np.array([sx, sy, sz]), np.array([dx, dy, dz])))  # antiparallel: rare
    else:
        qr = (dt + math.sqrt((sx * sx + sy * sy + sz * sz) * (dx * dx + dy * dy + dz * dz)), *cr)
        n = math.sqrt(sum(v * v for v in qr))
        qr = tuple(v / n for v in qr)
    if abs(qr[1]) > 1 - 1e-5 or abs(qr[2]) > 1 - 1e-5:
        qd_red = qd  # thrust vectors opposite: the full attitude is the reduced one
    else:
        qd_red = _qmul(qr, q)  # world-frame reduced desired attitude
    q_mix = _qmul((qd_red[0], -qd_red[1], -qd_red[2], -qd_red[3]), qd)
    if q_mix[0] < 0:
        q_mix = tuple(-v for v in q_mix)
    w = min(1.0, max(-1.0, q_mix[0]))
    z = min(1.0, max(-1.0, q_mix[3]))
    qd = _qmul(qd_red, (math.cos(yaw_weight * math.acos(w)), 0.0, 0.0, math.sin(yaw_weight * math.asin(z))))
    qe = _qmul((q[0], -q[1], -q[2], -q[3]), qd)
    k = 2.0 if qe[0] >= 0 else -2.0
    g = gains
    lim = rate_max
    return np.array([min(max(k * qe[1] * g[0], -lim[0]), lim[0]), min(max(k * qe[2] * g[1], -lim[1]), lim[1]),
                     min(max(k * qe[3] * g[2], -lim[2]), lim[2])])


def px4_rate_setpoint_reference(q: np.ndarray, q_sp: np.ndarray, gains=(MC_ROLL_P, MC_PITCH_P, MC_YAW_P),
                                yaw_weight: float = MC_YAW_WEIGHT, rate_max=RATE_MAX_RADPS) -> np.ndarray:
    """The same law with numpy and the frames helpers (the readable version; tests compare the two)."""
    q = np.asarray(q, float)
    qd = np.asarray(q_sp, float)
    e_z = quat_to_rot(q)[:, 2]
    e_z_d = quat_to_rot(qd)[:, 2]
    qd_red = quat_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
        qd_red = qd
    else:
        qd_red = quat_mul(qd_red, q)
    q_mix = quat_mul(quat_conj(qd_red), qd)
    if q_mix[0] < 0:
        q_mix = -q_mix
    w = min(1.0, max(-1.0, q_mix[0]))
    z = min(1.0, max(-1.0, q_mix[3]))
    qd = quat_mul(qd_red, np.array([math.cos(yaw_weight * math.acos(w)), 0.0, 0.0, math.sin(yaw_weight * math.asin(z))]))
    qe = quat_mul(quat_conj(q), qd)
    if qe[0] < 0:
        qe = -qe
    rate = 2.0 * qe[1:] * np.asarray(gains, float)
    return np.clip(rate, -np.asarray(rate_max), np.asarray(rate_max))


def rate_setpoint_from_params(q: np.ndarray, q_sp: np.ndarray, params) -> np.ndarray:
    """:func:`px4_rate_setpoint` with the gains and limits of a :class:`~companion.sim.px4.params.ParamTable`."""
    return px4_rate_setpoint(q, q_sp, (params["MC_ROLL_P"], params["MC_PITCH_P"], params["MC_YAW_P"]),
                             params["MC_YAW_WEIGHT"],
                             np.radians([params["MC_ROLLRATE_MAX"], params["MC_PITCHRATE_MAX"], params["MC_YAWRATE_MAX"]]))
