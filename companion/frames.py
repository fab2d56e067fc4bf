"""Every frame convention and conversion of the project, in one place.

Frames
------
* PX4: world **NED** (x North, y East, z Down), body **FRD** (x Forward, y Right, z Down).
* The paper (method.md section 3): world **ENU** (x East, y North, z Up), body **FLU**.
* Camera optical frame **cam**: x right, y down, z along the optical axis (OpenCV).
* Image: pixel u to the right, v down, origin top-left.

Quaternions are ``[w, x, y, z]`` (MAVLink order; rotorpy / scipy use ``[x, y, z, w]``: convert at
that edge with :func:`quat_wxyz_from_xyzw`).  ``R_a_to_b`` maps a vector's coordinates in frame
``a`` to frame ``b``: ``v_b = R_a_to_b @ v_a``.

Conversions
-----------
``M_ENU_NED`` swaps x/y and negates z; it is its own inverse.  ``M_FLU_FRD = diag(1, -1, -1)``,
also its own inverse.  So ``R_frd_to_ned = M_ENU_NED @ R_flu_to_enu @ M_FLU_FRD``.
"""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------- fixed frame maps
M_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # v_ned = M @ v_enu
M_FLU_FRD = np.diag([1.0, -1.0, -1.0])  # v_frd = M @ v_flu
GRAVITY_MPS2 = 9.80665

# Camera optical frame in body FRD with the optical axis along body x (mount pitch 0):
# cam x (right) = body y, cam y (down) = body z, cam z (forward) = body x.
_R_CAM0_TO_FRD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


def enu_to_ned(v_enu: np.ndarray) -> np.ndarray:
    return M_ENU_NED @ np.asarray(v_enu, dtype=float)


def ned_to_enu(v_ned: np.ndarray) -> np.ndarray:
    return M_ENU_NED @ np.asarray(v_ned, dtype=float)


def flu_to_frd(v_flu: np.ndarray) -> np.ndarray:
    return M_FLU_FRD @ np.asarray(v_flu, dtype=float)


def frd_to_flu(v_frd: np.ndarray) -> np.ndarray:
    return M_FLU_FRD @ np.asarray(v_frd, dtype=float)


def rot_flu_enu_to_frd_ned(R_flu_to_enu: np.ndarray) -> np.ndarray:
    """The paper's body-to-world rotation (FLU->ENU) as PX4's (FRD->NED)."""
    return M_ENU_NED @ np.asarray(R_flu_to_enu, dtype=float) @ M_FLU_FRD


def rot_frd_ned_to_flu_enu(R_frd_to_ned: np.ndarray) -> np.ndarray:
    """PX4's body-to-world rotation (FRD->NED) as the paper's (FLU->ENU)."""
    return M_ENU_NED @ np.asarray(R_frd_to_ned, dtype=float) @ M_FLU_FRD


# --------------------------------------------------------------------------- quaternions [w,x,y,z]
def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"cannot normalise quaternion {q}")
    q = q / n
    return q if q[0] >= 0 else -q  # canonical: w >= 0


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a*b (rotation b first, then a)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]], dtype=float)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion [w, x, y, z]."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion [w, x, y, z] (w >= 0) of a rotation matrix (Shepperd's method)."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    return quat_normalize(np.array(q))


def quat_wxyz_from_xyzw(q_xyzw: np.ndarray) -> np.ndarray:
    x, y, z, w = q_xyzw
    return np.array([w, x, y, z], dtype=float)


def quat_xyzw_from_wxyz(q_wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = q_wxyz
    return np.array([x, y, z, w], dtype=float)


def euler_zyx_from_quat(q: np.ndarray) -> tuple[float, float, float]:
    """(roll, pitch, yaw) in radians, ZYX Tait-Bryan, as PX4 reports them for FRD->NED."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    sinp = max(-1.0, min(1.0, 2 * (w * y - z * x)))
    pitch = math.asin(sinp)
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw


def quat_from_euler_zyx(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return quat_normalize(
        np.array(
            [
                cr * cp * cy + sr * sp * sy,
                sr * cp * cy - cr * sp * sy,
                cr * sp * cy + sr * cp * sy,
                cr * cp * sy - sr * sp * cy,
            ]
        )
    )


def tilt_rad(q_frd_to_ned: np.ndarray) -> float:
    """Angle between body z and world z (down): 0 when level."""
    R = quat_to_rot(q_frd_to_ned)
    return math.acos(max(-1.0, min(1.0, R[2, 2])))


def rot_y(angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# --------------------------------------------------------------------------- camera
def rot_cam_to_frd(mount_pitch_deg: float = 0.0) -> np.ndarray:
    """Camera optical frame -> body FRD.  Positive mount pitch tilts the optical axis UP.

    A positive rotation about body y (right) takes x (forward) toward -z (up) in FRD.
    """
    return rot_y(math.radians(mount_pitch_deg)) @ _R_CAM0_TO_FRD


class PinholeCamera:
    """Pinhole intrinsics K (no distortion): u = fx X/Z + cx, v = fy Y/Z + cy in the cam frame."""

    def __init__(self, fx_px: float, fy_px: float, cx_px: float, cy_px: float, width_px: int, height_px: int,
                 mount_pitch_deg: float = 0.0):
        self.fx_px, self.fy_px, self.cx_px, self.cy_px = float(fx_px), float(fy_px), float(cx_px), float(cy_px)
        self.width_px, self.height_px = int(width_px), int(height_px)
        self.mount_pitch_deg = float(mount_pitch_deg)  # + = optical axis tilted up from body x
        self.R_cam_to_frd = rot_cam_to_frd(mount_pitch_deg)

    @classmethod
    def from_config(cls, cam, mount_pitch_deg: float | None = None) -> "PinholeCamera":
        """From a :class:`companion.config.CameraConfig`."""
        return cls(cam.fx_px, cam.fy_px, cam.cx_px, cam.cy_px, cam.width_px, cam.height_px,
                   cam.mount_pitch_deg if mount_pitch_deg is None else mount_pitch_deg)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0, self.cx_px], [0, self.fy_px, self.cy_px], [0, 0, 1.0]])

    def project_cam(self, p_cam: np.ndarray) -> np.ndarray:
        """(N, 3) points in the cam frame -> (N, 2) pixels (NaN behind the camera)."""
        p = np.atleast_2d(np.asarray(p_cam, dtype=float))
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx_px * p[:, 0] / z + self.cx_px
            v = self.fy_px * p[:, 1] / z + self.cy_px
        uv = np.stack([u, v], axis=1)
        uv[z <= 1e-9] = np.nan
        return uv

    def project_ned(self, p_ned: np.ndarray, cam_pos_ned: np.ndarray, R_frd_to_ned: np.ndarray) -> np.ndarray:
        """World NED points -> pixels, for a camera at ``cam_pos_ned`` on a body with attitude R."""
        p = np.atleast_2d(np.asarray(p_ned, dtype=float)) - np.asarray(cam_pos_ned, dtype=float)
        R_ned_to_cam = (R_frd_to_ned @ self.R_cam_to_frd).T
        return self.project_cam(p @ R_ned_to_cam.T)

    def normalized(self, u_px, v_px):
        return (np.asarray(u_px, float) - self.cx_px) / self.fx_px, (np.asarray(v_px, float) - self.cy_px) / self.fy_px

    def gyro_frd_to_cam(self, omega_frd_radps: np.ndarray) -> np.ndarray:
        return self.R_cam_to_frd.T @ np.asarray(omega_frd_radps, dtype=float)

    def rotation_flow_pxps(self, u_px, v_px, omega_cam_radps: np.ndarray):
        """Image velocity (du/dt, dv/dt) in px/s of a static far point seen at (u, v) while the
        camera rotates at ``omega_cam_radps`` (cam frame).  The rotational part of the point
        interaction matrix (Chaumette & Hutchinson 2006), in normalised coordinates x, y:

            xdot = x y w_x - (1 + x^2) w_y + y w_z
            ydot = (1 + y^2) w_x - x y w_y - x w_z
        """
        x, y = self.normalized(u_px, v_px)
        wx, wy, wz = omega_cam_radps
        xdot = x * y * wx - (1 + x * x) * wy + y * wz
        ydot = (1 + y * y) * wx - x * y * wy - x * wz
        return self.fx_px * xdot, self.fy_px * ydot

    def vertical_fov_rad(self) -> float:
        return 2.0 * math.atan2(0.5 * self.height_px, self.fy_px)

    def horizontal_fov_rad(self) -> float:
        return 2.0 * math.atan2(0.5 * self.width_px, self.fx_px)


# --------------------------------------------------------------------------- headings
def wrap_pi(angle_rad: float) -> float:
    """An angle wrapped to [-pi, pi)."""
    return (float(angle_rad) + math.pi) % (2.0 * math.pi) - math.pi


def yaw_of_rot(R_body_to_world: np.ndarray) -> float:
    """ZYX yaw (heading of the body x axis projected on the horizontal plane) of a body->world
    rotation.  For FRD->NED it is PX4's yaw (clockwise from North); for FLU->ENU it is the paper's
    yaw (counter-clockwise from East)."""
    R = np.asarray(R_body_to_world, dtype=float)
    return math.atan2(R[1, 0], R[0, 0])


def yaw_enu_from_ned(yaw_ned_rad: float) -> float:
    """PX4 yaw (clockwise from North, NED) -> the paper's yaw (counter-clockwise from East, ENU)."""
    return wrap_pi(0.5 * math.pi - float(yaw_ned_rad))


def yaw_ned_from_enu(yaw_enu_rad: float) -> float:
    """The paper's yaw (ENU) -> PX4 yaw (NED).  The same map as :func:`yaw_enu_from_ned`."""
    return wrap_pi(0.5 * math.pi - float(yaw_enu_rad))
