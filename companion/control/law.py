"""The paper's model-free visual control law as pure functions (method.md section 3).

Symbols follow the paper.  The law itself is written in the paper's frames — body **FLU**, world
**ENU** (z up) — and converted once, at the output, to PX4's attitude FRD->NED through
:mod:`companion.frames`.  Image: pixel u right, v down.

* setpoint            s_x = c_x,  s_y = c_y + f_y tan(theta_frd + mu - eps)   (px; c = principal point,
                      = (W/2, H/2) for the shipped profiles; theta_frd is PX4's pitch, + nose-up;
                      mu the camera mount pitch, + up; eps the wanted elevation of the target's line
                      of sight, - below the drone.  mu = eps = 0 is the paper's s_y = c_y + f_y tan theta:
                      the target held on the horizon, i.e. at the drone's height.  With eps = mu < 0
                      (a camera looking down) it is held eps below the horizon: the drone settles
                      above the target, d tan|eps| above its centre at the stand-off range d.)
* errors              e_w = s_x - p_x,  e_h = s_y - p_y               (px; target left / above -> > 0)
                      de/dt = ds/dt - dp/dt: dp/dt by differencing the (predicted) box with the
                      real dt, ds_y/dt from the gyro (:func:`setpoint_rate`)
* forward accel.      a_hat^t = beta a_hat^{t-1} + (1 - beta) a_bar    (m/s^2)
* body accel. (FLU)   a = [a_hat, k_pphi e_w + k_dphi de_w, k_ptau e_h + k_dtau de_h]
* desired force (ENU) f_d = m (R a + [0, 0, g])                       (N; g compensates gravity)
* thrust              tau_d = (R^-1 f_d) . e_3                        (N, along the current body z)
* yaw                 psi_d = psi + (k_ppsi e_w + k_dpsi de_w) dt     (rad, ENU: CCW +, left -> +)
* attitude            r_3 = f_d/|f_d|, R_d = [r_1 r_2 r_3] orthonormal with heading psi_d
* to PX4              q_d = quat(M_ENU_NED R_d M_FLU_FRD), thrust_01 = tau_d / (m g) * hover

Desired-attitude construction (why not method.md's x_c form exactly): method.md builds
``r_2 = r_3 x x_c``, ``r_1 = r_2 x r_3`` with ``x_c = [cos psi_d, sin psi_d, 0]`` — orthonormal,
but its heading is psi_d in the ZXY sense, while psi (the current yaw) is measured, as PX4 reports
it, in the ZYX sense.  At a tilted attitude the two differ by a second-order term, and because
psi_d is rebuilt from psi at every step that difference becomes a spurious yaw rate (see
``tests/test_control_law.py::test_x_c_construction_drifts_heading_when_tilted``).  We use PX4's
own ``bodyzToAttitude`` form: ``y_c = [-sin psi_d, cos psi_d, 0]``, ``r_1 = y_c x r_3 / |.|``,
``r_2 = r_3 x r_1`` — orthonormal, det 1, and its ZYX heading is exactly psi_d.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from companion.frames import (
    GRAVITY_MPS2,
    PinholeCamera,
    rot_flu_enu_to_frd_ned,
    rot_to_quat,
    wrap_pi,
)

E3 = np.array([0.0, 0.0, 1.0])


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (np.cross costs ~50x more per call at 100 Hz)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _clip(x: float, lo: float, hi: float) -> float:
    return float(min(max(x, lo), hi))


@dataclass(frozen=True)
class Gains:
    """The paper's gains (method.md section 3): pixels -> m/s^2 (phi, tau) and rad/s (psi)."""

    kp_phi: float = 0.05
    kd_phi: float = 0.001
    kp_tau: float = 0.08
    kd_tau: float = 0.00025
    kp_psi: float = 0.095
    kd_psi: float = 0.0004


# --------------------------------------------------------------------------- image errors
def setpoint_angle(camera: PinholeCamera, theta_frd_rad: float, elevation_rad: float = 0.0) -> float:
    """theta + mu - eps (rad): the angle of the optical axis above the wanted line of sight."""
    return theta_frd_rad + math.radians(getattr(camera, "mount_pitch_deg", 0.0)) - elevation_rad


def pitch_compensated_setpoint(camera: PinholeCamera, theta_frd_rad: float,
                               elevation_rad: float = 0.0) -> tuple[float, float]:
    """(s_x, s_y) in px: where a target on the line of sight at elevation ``elevation_rad`` (from the
    horizontal, - = below) appears, s_y = c_y + f_y tan(theta_frd + mu - eps), mu the camera's
    mount pitch.  Pitching nose-down (theta_frd < 0) moves the setpoint up, so that such a target
    gives no vertical error (mu = eps = 0: the paper's target on the horizon)."""
    return camera.cx_px, camera.cy_px + camera.fy_px * math.tan(setpoint_angle(camera, theta_frd_rad, elevation_rad))


def setpoint_rate(camera: PinholeCamera, roll_rad: float, theta_frd_rad: float, gyro_frd_radps,
                  elevation_rad: float = 0.0) -> float:
    """ds_y/dt (px/s) from the gyro: f_y sec^2(theta + mu - eps) dtheta/dt, dtheta/dt = q cos(phi) - r sin(phi)
    (ZYX Euler rates).  Differentiating s_y through the attitude estimate instead would turn its
    noise (PX4 attitude jitter x f_y / dt) into thrust jitter through k_dtau."""
    theta_dot = gyro_frd_radps[1] * math.cos(roll_rad) - gyro_frd_radps[2] * math.sin(roll_rad)
    c = math.cos(setpoint_angle(camera, theta_frd_rad, elevation_rad))
    return camera.fy_px * theta_dot / (c * c)


def slew(prev: float | None, x: float, rate_max: float, dt_s: float) -> float:
    """x moved from ``prev`` by at most rate_max * dt (prev None: x)."""
    if prev is None or dt_s <= 0.0 or not math.isfinite(rate_max):
        return x
    step = rate_max * dt_s
    return float(min(max(x, prev - step), prev + step))


def image_errors(s_xy: tuple[float, float], p_xy: np.ndarray) -> tuple[float, float]:
    """(e_w, e_h) = (s_x - p_x, s_y - p_y) in px: target left of / above the setpoint -> > 0."""
    return float(s_xy[0] - p_xy[0]), float(s_xy[1] - p_xy[1])


def filtered_derivative(e_prev: float, e: float, de_prev: float, dt_s: float, tau_s: float) -> float:
    """d e/dt with the real dt (units/s), low-passed with time constant ``tau_s`` (0 = raw)."""
    if dt_s <= 0.0:
        return de_prev
    raw = (e - e_prev) / dt_s
    if tau_s <= 0.0:
        return raw
    k = dt_s / (tau_s + dt_s)
    return de_prev + k * (raw - de_prev)


def complementary_filter(a_hat_prev: float, a_bar: float, beta: float) -> float:
    """a_hat^t = beta a_hat^{t-1} + (1 - beta) a_bar (the paper's jerk limiter on the push)."""
    return beta * a_hat_prev + (1.0 - beta) * a_bar


# --------------------------------------------------------------------------- force and thrust
def body_acceleration(a_theta: float, e_w: float, de_w: float, e_h: float, de_h: float, g: Gains,
                      lateral_max_mps2: float = math.inf) -> np.ndarray:
    """a in body FLU (m/s^2): forward push, lateral (left +) and vertical (up +) PD terms, the
    last two clipped to +-``lateral_max_mps2``."""
    a_y = _clip(g.kp_phi * e_w + g.kd_phi * de_w, -lateral_max_mps2, lateral_max_mps2)
    a_z = _clip(g.kp_tau * e_h + g.kd_tau * de_h, -lateral_max_mps2, lateral_max_mps2)
    return np.array([a_theta, a_y, a_z])


def desired_force(mass_kg: float, R_flu_to_enu: np.ndarray, a_flu: np.ndarray) -> np.ndarray:
    """f_d = m (R a + [0, 0, g]) in ENU (N): gravity is compensated, so hover is f_d = [0, 0, m g]."""
    return mass_kg * (np.asarray(R_flu_to_enu) @ np.asarray(a_flu) + GRAVITY_MPS2 * E3)


def desired_force_level(mass_kg: float, psi_enu_rad: float, a_flu: np.ndarray) -> np.ndarray:
    """Stand-off mode's variant: the push and the lateral term act in the LEVEL heading frame
    (yaw-only rotation) and the vertical term along world up,
    f_d = m (R_psi [a_x, a_y, 0] + [0, 0, a_z + g]).  With the paper's R a, a forward push along a
    nose-down body x also pushes down (-a sin theta: -2 m/s^2 at 5 m/s^2 and 25 deg), which the
    vertical image loop must then fight; this form keeps altitude and approach decoupled."""
    c, s = math.cos(psi_enu_rad), math.sin(psi_enu_rad)
    a = np.asarray(a_flu, dtype=float)
    return mass_kg * np.array([c * a[0] - s * a[1], s * a[0] + c * a[1], a[2] + GRAVITY_MPS2])


def limit_force_tilt(f_d_enu: np.ndarray, tilt_max_rad: float, min_up_frac: float = 0.2,
                     mass_kg: float = 1.0) -> np.ndarray:
    """Keep f_d pointing up (at least ``min_up_frac`` of m g) and within ``tilt_max_rad`` of the
    vertical by shrinking its horizontal part (the vertical part, i.e. altitude, wins)."""
    f = np.array(f_d_enu, dtype=float)
    f[2] = max(f[2], min_up_frac * mass_kg * GRAVITY_MPS2)
    h = math.hypot(f[0], f[1])
    h_max = f[2] * math.tan(tilt_max_rad)
    if h > h_max:
        f[:2] *= h_max / h
    return f


def thrust_along_body_z(f_d_enu: np.ndarray, R_flu_to_enu: np.ndarray) -> float:
    """tau_d = (R^-1 f_d)^T e_3: the part of f_d along the CURRENT body z (N)."""
    return float((np.asarray(R_flu_to_enu).T @ np.asarray(f_d_enu))[2])


def normalized_thrust(tau_d_N: float, mass_kg: float, hover_thrust_01: float, thrust_min_01: float,
                      thrust_max_01: float) -> float:
    """PX4's 0..1 thrust: hover thrust makes m g (PX4 applies no hover scaling itself)."""
    t = tau_d_N / (mass_kg * GRAVITY_MPS2) * hover_thrust_01
    return float(min(max(t, thrust_min_01), thrust_max_01))


# --------------------------------------------------------------------------- yaw and attitude
def desired_yaw(psi_enu_rad: float, e_w: float, de_w: float, g: Gains, dt_s: float,
                max_offset_rad: float = math.inf) -> float:
    """psi_d = psi + (k_ppsi e_w + k_dpsi de_w) dt  (ENU, CCW +: target left -> turn left).

    The offset is clipped to +-``max_offset_rad``: PX4's attitude loop turns a yaw offset into a
    yaw rate (MC_YAW_P x offset), so this bounds the yaw rate the setpoint asks for."""
    d = _clip((g.kp_psi * e_w + g.kd_psi * de_w) * dt_s, -max_offset_rad, max_offset_rad)
    return wrap_pi(psi_enu_rad + d)


def desired_rotation(f_d_enu: np.ndarray, psi_d_enu_rad: float) -> np.ndarray:
    """R_d (FLU->ENU) = [r_1 r_2 r_3]: r_3 along f_d, ZYX heading psi_d (see the module doc)."""
    f = np.asarray(f_d_enu, dtype=float)
    n = float(np.linalg.norm(f))
    r3 = f / n if n > 1e-9 else E3.copy()
    y_c = np.array([-math.sin(psi_d_enu_rad), math.cos(psi_d_enu_rad), 0.0])
    r1 = _cross(y_c, r3)
    n1 = float(np.linalg.norm(r1))
    if n1 < 1e-6:  # r_3 along y_c (90 deg roll): cannot happen within the tilt limit; stay defined
        r1 = _cross(_cross(r3, np.array([math.cos(psi_d_enu_rad), math.sin(psi_d_enu_rad), 0.0])), r3)
        n1 = float(np.linalg.norm(r1))
    r1 /= n1
    r2 = _cross(r3, r1)
    return np.column_stack([r1, r2, r3])


def desired_rotation_x_c(f_d_enu: np.ndarray, psi_d_enu_rad: float) -> np.ndarray:
    """method.md's literal construction (x_c = [cos psi_d, sin psi_d, 0], r_2 = r_3 x x_c,
    r_1 = r_2 x r_3).  Kept for the test that shows why :func:`desired_rotation` is used."""
    f = np.asarray(f_d_enu, dtype=float)
    r3 = f / np.linalg.norm(f)
    x_c = np.array([math.cos(psi_d_enu_rad), math.sin(psi_d_enu_rad), 0.0])
    r2 = _cross(r3, x_c)
    r2 /= np.linalg.norm(r2)
    r1 = _cross(r2, r3)
    return np.column_stack([r1, r2, r3])


def px4_attitude(R_d_flu_to_enu: np.ndarray) -> np.ndarray:
    """R_d (FLU->ENU) -> PX4's q_d FRD->NED [w, x, y, z]."""
    return rot_to_quat(rot_flu_enu_to_frd_ned(R_d_flu_to_enu))
