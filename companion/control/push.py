"""The stand-off push's inputs from one tracked box, pure functions (``VisualController._push``):
the measured size the regulator reads, the ground ranges under the box's bottom, and the push a
camera fixed to the body may take before the box leaves its view."""

from __future__ import annotations

import math

import numpy as np

from companion.control.standoff import ground_range_m
from companion.frames import GRAVITY_MPS2, PinholeCamera
from companion.messages import TargetEstimate

VIEW_MIN_RAD = math.radians(3.0)  # the view bound never falls below this pitch's push (a box too tall to fit)


def measured_size(estimate: TargetEstimate, box: np.ndarray) -> tuple[float, float | None, object]:
    """``(h_px, w_px, key)`` for the regulator: the tracker's measured box (this frame's, not the
    prediction) where it has one, else ``box``; ``w_px`` None without a measured width; ``key``
    names the measurement (its frame, else its rounded box) so one frame is counted once."""
    mb = estimate.measured_box_xywh_px
    mb = np.asarray(mb, dtype=float) if mb is not None else box
    ok = mb.shape == (4,) and bool(np.all(np.isfinite(mb)))
    h_px = float(mb[3]) if (ok and mb[3] > 0) else float(box[3])
    w_px = float(mb[2]) if (ok and mb[2] > 0) else None
    key = estimate.frame_seq if estimate.frame_seq >= 0 else tuple(np.round(mb, 3))
    return h_px, w_px, key


def ground_ranges(scfg, camera: PinholeCamera, box: np.ndarray, R_frd_ned: np.ndarray,
                  height_m: float | None) -> tuple[float | None, float | None]:
    """``(d_g, d_g_far)`` (m): where the ray through the box's bottom centre (the target's feet)
    meets the ground, and (``carry_ground_range``) the same ``size_noise_px`` higher, the farthest
    it may be; None each when off, when the feet are out of the view or the ray misses the ground."""
    if not scfg.ground_range or not float(box[1] + box[3]) < camera.height_px - 1.0:
        return None, None
    u_px, v_px = float(box[0] + 0.5 * box[2]), float(box[1] + box[3])
    d_g = ground_range_m(u_px, v_px, camera, R_frd_ned, height_m)
    d_g_far = ground_range_m(u_px, v_px - scfg.size_noise_px, camera, R_frd_ned, height_m) if scfg.carry_ground_range else None
    return d_g, d_g_far


def view_push_max_mps2(camera: PinholeCamera, box: np.ndarray, margin_deg: float, eps_rad: float) -> float:
    """The largest forward push whose pitch keeps the box in the view of a camera fixed to the
    body: the target sits ``mu - eps`` above the optical axis, the pitch may use what is left of
    half the vertical field of view beyond half the box and ``margin_deg``."""
    half_box = math.atan2(0.5 * float(box[3]), camera.fy_px)
    th = (0.5 * camera.vertical_fov_rad() - half_box - math.radians(margin_deg)
          + math.radians(camera.mount_pitch_deg) - eps_rad)
    return GRAVITY_MPS2 * math.tan(max(th, VIEW_MIN_RAD))
