"""The paper's box EKF (method.md section 2): constant velocity + gyro compensation, in pixels.

State ``x = [x, y, w, h, xdot, ydot]``: the box's top-left corner and size (px) and the image
velocity of the box (px/s) that is NOT explained by the camera's rotation.  Input ``u`` = the body
rates, rotated into the camera optical frame (``omega_cam = R_cam_to_frd^T omega_frd``).

Process model over a step ``dt`` (s), with the box centre ``c = (x + w/2, y + h/2)``::

    x' = x + (xdot + f_u(c, omega)) dt        y' = y + (ydot + f_v(c, omega)) dt
    w' = w    h' = h    xdot' = xdot    ydot' = ydot

``(f_u, f_v)`` is the image velocity that a pure camera rotation gives a static far point seen at
``c`` (rotational part of the interaction matrix, :meth:`PinholeCamera.rotation_flow_pxps`), with
normalised coordinates ``x_n = (c_u - c_x)/f_x``, ``y_n = (c_v - c_y)/f_y``::

    f_u = f_x ( x_n y_n w_x - (1 + x_n^2) w_y + y_n w_z )
    f_v = f_y ( (1 + y_n^2) w_x - x_n y_n w_y - x_n w_z )

Jacobian ``F = df/dx = I + dt G`` where the only non-zero entries of ``G`` are
``G[0,4] = G[1,5] = 1`` and the derivatives of the flow through the centre
(``dc_u/dx = 1``, ``dc_u/dw = 1/2``, ``dc_v/dy = 1``, ``dc_v/dh = 1/2``)::

    a = df_u/dc_u = y_n w_x - 2 x_n w_y            b = df_u/dc_v = (f_x/f_y)(x_n w_x + w_z)
    c = df_v/dc_u = -(f_y/f_x)(y_n w_y + w_z)      d = df_v/dc_v = 2 y_n w_x - x_n w_y
    G[0, 0:4] = [a, b, a/2, b/2]                   G[1, 0:4] = [c, d, c/2, d/2]

Without rates (or with ``use_gyro`` off) the flow is zero and ``F`` is the linear constant-velocity
matrix.  The measurement is the chosen box, ``z = H x`` with ``H = [I_4 0]`` (linear).

Q and R come from the profile (``tracker.ekf``).  The paper gives Q per prediction step at its IMU
rate; here Q is scaled by ``dt / q_reference_dt_s`` so that the filter's behaviour does not depend
on how often ``predict`` is called.  Long steps are split into sub-steps of at most ``max_step_s``
so that the first-order integration of the flow stays accurate.
"""

from __future__ import annotations

import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from companion.frames import PinholeCamera

_NMAX = 3.0
_H = np.hstack([np.eye(4), np.zeros((4, 2))])


def rotation_flow_and_jacobian(centre_px: np.ndarray, omega_cam: np.ndarray, cam: PinholeCamera):
    """Flow (f_u, f_v) px/s at the centre, and its 2x2 derivative w.r.t. the centre (1/s).

    A box predicted far outside the view (|x_n| or |y_n| > ``_NMAX``) gets the flow of the nearest
    point at that limit (and a zero derivative): beyond it the far-point model means nothing and
    the flow would grow quadratically while coasting.
    """
    xr = (centre_px[0] - cam.cx_px) / cam.fx_px
    yr = (centre_px[1] - cam.cy_px) / cam.fy_px
    xn = min(max(xr, -_NMAX), _NMAX)
    yn = min(max(yr, -_NMAX), _NMAX)
    wx, wy, wz = float(omega_cam[0]), float(omega_cam[1]), float(omega_cam[2])
    fu = cam.fx_px * (xn * yn * wx - (1 + xn * xn) * wy + yn * wz)
    fv = cam.fy_px * ((1 + yn * yn) * wx - xn * yn * wy - xn * wz)
    a = yn * wx - 2 * xn * wy
    b = (cam.fx_px / cam.fy_px) * (xn * wx + wz)
    c = -(cam.fy_px / cam.fx_px) * (yn * wy + wz)
    d = 2 * yn * wx - xn * wy
    if xn != xr:
        a = c = 0.0
    if yn != yr:
        b = d = 0.0
    return np.array([fu, fv]), np.array([[a, b], [c, d]])


def process_model(x: np.ndarray, dt: float, omega_cam: np.ndarray | None, cam: PinholeCamera | None):
    """f(x, u) and its Jacobian F for one step (pure; used by the filter and by the tests)."""
    x = np.asarray(x, dtype=float).reshape(6)
    G = np.zeros((6, 6))
    G[0, 4] = G[1, 5] = 1.0
    flow = np.zeros(2)
    if omega_cam is not None and cam is not None:
        centre = np.array([x[0] + 0.5 * x[2], x[1] + 0.5 * x[3]])
        flow, J = rotation_flow_and_jacobian(centre, omega_cam, cam)
        G[0, 0:4] = [J[0, 0], J[0, 1], 0.5 * J[0, 0], 0.5 * J[0, 1]]
        G[1, 0:4] = [J[1, 0], J[1, 1], 0.5 * J[1, 0], 0.5 * J[1, 1]]
    xn = x.copy()
    xn[0] += (x[4] + flow[0]) * dt
    xn[1] += (x[5] + flow[1]) * dt
    return xn, np.eye(6) + dt * G


class BoxEkf:
    """filterpy ExtendedKalmanFilter around :func:`process_model`.  Not thread-safe: the tracker locks."""

    def __init__(self, cfg, camera: PinholeCamera | None = None):
        self.cfg = cfg
        self.camera = camera
        self.q_ref_dt_s = float(getattr(cfg, "q_reference_dt_s", 0.01))
        self.max_step_s = float(getattr(cfg, "max_step_s", 0.02))
        self._Q = np.diag(np.asarray(cfg.q_diag, dtype=float))
        self._R = np.diag(np.asarray(cfg.r_diag, dtype=float))
        self.kf = ExtendedKalmanFilter(dim_x=6, dim_z=4)
        self.initialised = False

    # ------------------------------------------------------------------ state
    def init(self, box_xywh_px: np.ndarray, velocity_pxps: np.ndarray | None = None) -> None:
        b = np.asarray(box_xywh_px, dtype=float).reshape(4)
        v = np.zeros(2) if velocity_pxps is None else np.asarray(velocity_pxps, float).reshape(2)
        self.kf.x = np.concatenate([b, v]).reshape(6, 1)
        r = np.asarray(self.cfg.r_diag, dtype=float)
        vv = float(self.cfg.initial_velocity_var_px2ps2)
        self.kf.P = np.diag([r[0], r[1], r[2], r[3], vv, vv])
        self.kf.R = self._R.copy()
        self.initialised = True

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.reshape(6).copy()

    @property
    def box(self) -> np.ndarray:
        return self.kf.x.reshape(6)[:4].copy()

    @property
    def velocity(self) -> np.ndarray:
        return self.kf.x.reshape(6)[4:].copy()

    # ------------------------------------------------------------------ filter
    def omega_cam(self, gyro_frd_radps: np.ndarray | None) -> np.ndarray | None:
        if gyro_frd_radps is None or self.camera is None or not getattr(self.cfg, "use_gyro", True):
            return None
        g = np.asarray(gyro_frd_radps, dtype=float).reshape(3)
        if not np.all(np.isfinite(g)):
            return None  # a bad sample: predict without compensation rather than poison the state
        return self.camera.gyro_frd_to_cam(g)

    def predict(self, dt_s: float, gyro_frd_radps: np.ndarray | None = None) -> None:
        if not self.initialised or not (dt_s > 0.0) or not math.isfinite(dt_s):
            return
        self._good = self.kf.x.reshape(6).copy()
        w = self.omega_cam(gyro_frd_radps)
        n = max(1, int(math.ceil(dt_s / self.max_step_s))) if w is not None else 1
        h = dt_s / n
        Q = self._Q * (h / self.q_ref_dt_s)
        for _ in range(n):
            xn, F = process_model(self.kf.x, h, w, self.camera)
            self.kf.F = F
            self.kf.Q = Q
            self.kf.x = xn.reshape(6, 1)
            self.kf.P = F @ self.kf.P @ F.T + Q
        self._keep_size_positive()
        self._keep_finite()

    def update(self, box_xywh_px: np.ndarray) -> None:
        z = np.asarray(box_xywh_px, dtype=float).reshape(4, 1)
        if not self.initialised:
            self.init(z.reshape(4))
            return
        if not np.all(np.isfinite(z)):
            return
        self.kf.update(z, HJacobian=lambda _x: _H, Hx=lambda x: _H @ x, R=self._R)
        self._keep_size_positive()

    def _keep_finite(self) -> None:
        """Never let a runaway prediction poison the filter: cap the covariance, restart if NaN."""
        if not (np.all(np.isfinite(self.kf.x)) and np.all(np.isfinite(self.kf.P))):
            self.init(self._good[:4], np.zeros(2))
            return
        np.clip(self.kf.x, -1e6, 1e6, out=self.kf.x)
        if float(np.max(np.abs(self.kf.P))) > 1e12:
            self.kf.P = np.diag(np.minimum(np.diag(self.kf.P), 1e12))

    def _keep_size_positive(self) -> None:
        x = self.kf.x
        x[2, 0] = max(float(x[2, 0]), 1.0)
        x[3, 0] = max(float(x[3, 0]), 1.0)
