"""The stand-off regulator's box-height filter (:mod:`standoff`): a constant-velocity Kalman filter on
x = [ln h, eta = d ln h / dt], so the growth rate is not a raw difference of noisy boxes.

    predict:  x <- F x + [dt^2 / 2, dt] u,  P <- F P F^T + q [[dt^3/3, dt^2/2], [dt^2/2, dt]],  F = [[1, dt], [0, 1]]
    update:   z = ln h,  r = (sigma_px / h)^2 + sigma_rel^2,  K = P H^T / (H P H^T + r),  H = [1, 0]

u (1/s^2): a known rate of the growth rate held over the step -- the regulator's feed-forward of its
own acceleration (d eta / dt = a_c / d_hat + eta^2).  Relative noise sigma_rel: a detector's box is off
by a fraction of its size, not by a few pixels.
"""

from __future__ import annotations

import math

import numpy as np


class LogSizeFilter:
    """Kalman filter on x = [ln h, d ln h / dt] with white-jerk-like process noise ``q``."""

    def __init__(self, q: float = 1.0):
        self.q = float(q)
        self.reset()

    def reset(self) -> None:
        self.x = np.zeros(2)
        self.P = np.diag([1.0, 1.0])
        self.t_s: float | None = None

    @property
    def ready(self) -> bool:
        return self.t_s is not None

    def predict(self, t_s: float, u_1ps2: float = 0.0) -> None:
        """Advance to t_s; ``u_1ps2``: a known rate of the growth rate (d eta / dt, 1/s^2) held over
        the step (the regulator's feed-forward of its own acceleration, see StandoffRegulator.step)."""
        if self.t_s is None:
            return
        dt = t_s - self.t_s
        if dt <= 0.0:
            return
        F = np.array([[1.0, dt], [0.0, 1.0]])
        Q = self.q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        self.x = F @ self.x + np.array([0.5 * dt * dt, dt]) * u_1ps2
        self.P = F @ self.P @ F.T + Q
        self.t_s = t_s

    def innovation(self, t_s: float, h_px: float, sigma_px: float, sigma_rel: float = 0.0,
                   u_1ps2: float = 0.0) -> float:
        """|ln h - predicted ln h| / its sigma at t_s (0 before the first update); no state change."""
        if self.t_s is None:
            return 0.0
        dt = max(0.0, t_s - self.t_s)
        x0 = self.x[0] + dt * self.x[1] + 0.5 * dt * dt * u_1ps2
        p00 = self.P[0, 0] + 2 * dt * self.P[0, 1] + dt * dt * self.P[1, 1] + self.q * dt**3 / 3
        r = (sigma_px / max(h_px, 1.0)) ** 2 + sigma_rel**2
        return abs(math.log(max(h_px, 1.0)) - x0) / math.sqrt(p00 + r)

    def update(self, t_s: float, h_px: float, sigma_px: float, sigma_rel: float = 0.0, u_1ps2: float = 0.0) -> None:
        z = math.log(max(h_px, 1.0))
        r = (sigma_px / max(h_px, 1.0)) ** 2 + sigma_rel**2
        if self.t_s is None:
            self.x = np.array([z, 0.0])
            self.P = np.diag([r, 0.25])  # growth rate unknown: +-0.5 /s
            self.t_s = t_s
            return
        self.predict(t_s, u_1ps2)
        H = np.array([1.0, 0.0])
        S = float(H @ self.P @ H) + r
        K = self.P @ H / S
        self.x = self.x + K * (z - self.x[0])
        self.P = (np.eye(2) - np.outer(K, H)) @ self.P
