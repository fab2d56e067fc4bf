"""VisualController: the paper's law (``law.py``) made safe to fly, as a CommandSource.

``step(estimate, imu, t_s)`` runs at IMU rate (100 Hz) on the tracker's predicted box and returns
an :class:`AttitudeThrust` for PX4 (q FRD->NED, thrust 0..1).  What it promises:

* TRACKING: the law, with tilt (on f_d), thrust range, lateral/vertical correction and yaw-rate
  limits (the yaw offset psi_d - psi is bounded by yaw_rate_max / MC_YAW_P).  ``mode`` "paper":
  a_bar = pitch_accel_mps2 (constant push); "standoff": a_bar from :mod:`standoff`, bounded by
  +-pitch_accel_mps2, and the force built in the level heading frame (``law.desired_force_level``).
  Both fly the controller's one set of image PD gains (kp_phi ... kd_psi).
* COASTING: the forward push decays as exp(-t_coast / coast_decay_s); lateral, vertical and yaw
  corrections keep running on the EKF prediction, never exceed, per axis, the magnitude they had
  at the last TRACKING step, and fade with the same factor (so the vehicle levels out smoothly).
  In stand-off mode with ``standoff.coast_brake_accel_mps2``, the push is also bounded so that the
  drone does not advance along the last line of sight past the stand-off from the last range
  reading (:mod:`coast`): the faded push fades only what we command, not the speed we have.
* Altitude guard (:mod:`altitude`): the desired force's vertical part is bounded so that the vehicle
  stays between ``altitude.floor_m`` and ``altitude.ceiling_m`` above the ground, in both modes.
* Rate / latency-aware (:mod:`timing`): the perception rate and latency measured online scale the
  image gains, the forward push and the closing-speed bounds (``info["timing_scale"]``).
* LOST, IDLE or no estimate: level at hover thrust on the current heading (source "level-out").
* Non-finite IMU / estimate / result: the same level/hover command with source "fallback" and
  ``info["reason"]``; nothing non-finite ever leaves ``step``.
* A stale estimate (estimate.t_s < t_s: the app reused it) is carried to t_s by the rotation flow
  of the current gyro (at most derivative_reset_dt_s).
* The error derivatives restart (value 0) on the first step, on any track-state change (so a
  re-acquisition never spikes) and after a gap longer than derivative_reset_dt_s.
* Robust to a loose, jumpy, low-rate detector: between measurements the box-centre rate is the
  tracker's prediction; the jump a new measurement makes enters at the rate it implies over the
  time since the previous measurement (a 5 Hz box that moved 20 px is 100 px/s, not 2000 px/s), and
  the rate is bounded by image_rate_max_pxps; the lateral / vertical corrections are slew-limited
  (correction_jerk_max_mps3: a bounded thrust slew, no bang-bang between the thrust limits); in
  stand-off mode the speed the controller itself commanded bounds the push (standoff.py), and a box
  of implausible aspect (a part of the target) is not followed: push brakes, the lateral / vertical
  corrections slew to zero and the heading holds until a plausible box returns.
* Flying height (target_elevation_deg = eps*, with the camera mount pitch mu): the setpoint is
  s_y = c_y + f_y tan(theta + mu - eps) (law.py), the line of sight's elevation eps scaled with the
  target's apparent size, tan eps = tan eps* min(h / h*, 1) (h* the stand-off box height).  As
  h / h* = d* / d, the height above the target's centre, d tan eps = d* tan eps*, is the same at
  every range beyond the stand-off (and lower inside it): far away the drone does not climb to see the target |eps*| below it, and it
  arrives at the stand-off |eps*| above it (with mu = eps*, the target then sits at the image
  centre).  eps* = 0 is the paper's setpoint (the target on the horizon).

``info`` carries the diagnostics for plots: e_w_px, e_h_px, s_y_px, de_w_pxps, de_h_pxps,
a_bar_mps2, a_theta_mps2, a_y_mps2, a_z_mps2, tau_d_N, psi_d_rad (ENU), yaw_offset_rad, tilt_d_deg...
"""

from __future__ import annotations

import math

import numpy as np

from companion.control import altitude, law, push
from companion.control.coast import CoastAdvance
from companion.control.law import _clip
from companion.control.standoff import StandoffRegulator, pixel_ray_ned
from companion.control.timing import PerceptionTiming
from companion.frames import (
    PinholeCamera,
    euler_zyx_from_quat,
    quat_from_euler_zyx,
    quat_to_rot,
    rot_frd_ned_to_flu_enu,
    tilt_rad,
    yaw_of_rot,
)
from companion.messages import AttitudeThrust, ImuSample, TargetEstimate, TrackState


class VisualController:
    """CommandSource for the app's 100 Hz loop (see the module doc)."""

    def __init__(self, cfg, camera: PinholeCamera):
        self.cfg = cfg
        self.camera = camera
        self.mode: str = cfg.mode
        self.gains = law.Gains(cfg.kp_phi, cfg.kd_phi, cfg.kp_tau, cfg.kd_tau, cfg.kp_psi, cfg.kd_psi)
        t = cfg.timing  # measured across engagements: a reset does not make the computer faster
        self.timing = PerceptionTiming(t.delay_tolerated_s, t.scale_min, t.window_s)
        self.standoff = StandoffRegulator(cfg.standoff, camera.height_px, camera.fy_px, cfg.pitch_accel_mps2)
        b = cfg.standoff.coast_brake_accel_mps2
        self.coast = CoastAdvance(b) if (cfg.mode == "standoff" and b > 0.0) else None
        self._yaw_ned_last = 0.0
        self.reset()

    def set_hover_thrust(self, value_01: float) -> None:
        """PX4's MPC_THR_HOVER (or the profile's pin), known at connect
        (:func:`companion.control.hover.resolve_hover_thrust`)."""
        self.cfg = self.cfg.model_copy(update={"hover_thrust_01": float(value_01)})

    # ------------------------------------------------------------------ state
    def reset(self) -> None:
        self.a_theta = 0.0  # a_hat_theta, the filtered forward push (m/s^2)
        self._reset_derivatives()
        self._t_last: float | None = None
        self._state_last: TrackState | None = None
        self._last_tracked = (0.0, 0.0, 0.0, 0.0)  # a_bar, a_y, a_z, yaw offset at the last TRACKING step
        self._coast_start: float | None = None
        self._a_corr: tuple[float, float] | None = None  # last lateral / vertical correction (slew)
        self.standoff.reset()
        if self.coast is not None:
            self.coast.reset()

    def _reset_derivatives(self) -> None:
        self._e_prev: tuple[float, float] | None = None  # previous box centre (px) and its rate
        self._de = (0.0, 0.0)
        self._seq_prev: int | None = None  # frame_seq at the previous step, and when it last changed
        self._t_meas: float | None = None

    # ------------------------------------------------------------------ helpers
    def _level(self, t_s: float, source: str, reason: str, q: np.ndarray | None = None) -> AttitudeThrust:
        """Level at hover thrust on the current (else the last known) heading."""
        yaw = self._yaw_ned_last
        if q is not None and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6:
            yaw = euler_zyx_from_quat(q)[2]
        self.a_theta = 0.0
        self._reset_derivatives()
        self._coast_start = None
        self._a_corr = (0.0, 0.0)  # level: no correction; the next one slews in from zero
        self.standoff.reset()
        if self.coast is not None:
            self.coast.reset()
        if math.isfinite(t_s):
            self.standoff.observe_accel(t_s, 0.0)  # level: no forward acceleration commanded
            self.standoff.observe_closing_speed(t_s, None)  # and no line of sight
        return AttitudeThrust(t_s=float(t_s) if math.isfinite(t_s) else 0.0,
                              q_frd_to_ned=quat_from_euler_zyx(0.0, 0.0, yaw),
                              thrust_01=float(self.cfg.hover_thrust_01), source=source,
                              info={"reason": reason, "mode": self.mode})

    def _elevation(self, box: np.ndarray) -> float:
        """eps (rad): the wanted elevation of the line of sight to the target (see the module doc)."""
        eps0 = math.radians(self.cfg.target_elevation_deg)
        if eps0 == 0.0:
            return 0.0
        f = self.standoff.filter
        h = math.exp(float(f.x[0])) if f.ready else float(box[3])  # gated, smoothed in stand-off mode
        # capped at 1: inside the stand-off (or with a box grown by the target's top face seen from
        # above, or by context) eps stays eps*; a larger eps there would climb, see more of the top,
        # grow the box and climb again (measured: 3.2-3.9 m under a 2.8 m ceiling with a 1.5 cap)
        ratio = min(max(h / self.standoff.h_star_px, 0.0), 1.0)
        return math.atan(math.tan(eps0) * ratio)

    def _altitude_guard(self, f_d: np.ndarray, imu: ImuSample, height: tuple[float | None, str],
                        info: dict) -> np.ndarray:
        """f_d with its vertical part bounded to the floor / ceiling (altitude.py); ``height``: this
        step's (height above ground, its source); unknown height: unchanged (info says so)."""
        g = self.cfg.altitude
        h, src = height
        vz = imu.vz_ned_mps
        info["height_m"], info["height_source"] = h, src
        if h is None:
            info["altitude_guard"] = "no height"
            return f_d
        v_up = -float(vz) if vz is not None and math.isfinite(vz) else 0.0
        lo, hi = altitude.vertical_accel_bounds(h, v_up, g.floor_m, g.ceiling_m, g.brake_accel_mps2,
                                                g.velocity_gain_per_s)
        f_b, acted = altitude.bound_vertical_force(f_d, self.cfg.mass_kg, lo, hi)
        info.update({"a_up_min_mps2": lo, "a_up_max_mps2": hi, "altitude_guard": "bounding" if acted else "clear"})
        return f_b

    # ------------------------------------------------------------------ the step
    def step(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust:
        if self.cfg.hover_thrust_01 is None:
            raise RuntimeError("no hover thrust (PX4's MPC_THR_HOVER not read, none pinned)")
        try:
            return self._step(estimate, imu, t_s)
        except (ValueError, FloatingPointError, ZeroDivisionError, np.linalg.LinAlgError) as e:
            self._state_last = None
            return self._level(t_s, "fallback", f"controller error: {e}")

    def _attitude_thrust(self, a: np.ndarray, psi: float, psi_d: float, R_enu: np.ndarray, imu: ImuSample, height,
                         info: dict, t_s: float) -> tuple[np.ndarray, float, float]:
        """The body acceleration ``a`` to PX4's attitude setpoint and normalised thrust: the desired
        force (level in stand-off, the paper's in paper mode), the altitude guard, the tilt limit;
        -> (q_d, thrust_01, tau_d_N).  Tells the stand-off the forward acceleration commanded."""
        cfg = self.cfg
        if self.mode == "standoff":
            f_d = law.desired_force_level(cfg.mass_kg, psi, a)
        else:
            f_d = law.desired_force(cfg.mass_kg, R_enu, a)
        f_d = self._altitude_guard(f_d, imu, height, info)
        f_lim = law.limit_force_tilt(f_d, math.radians(cfg.tilt_max_deg), mass_kg=cfg.mass_kg)
        # the forward (heading) acceleration actually commanded, for the box-free speed bound
        self.standoff.observe_accel(t_s, (math.cos(psi) * f_lim[0] + math.sin(psi) * f_lim[1]) / cfg.mass_kg)
        tau_d = law.thrust_along_body_z(f_lim, R_enu)
        thrust = law.normalized_thrust(tau_d, cfg.mass_kg, cfg.hover_thrust_01, cfg.thrust_min_01, cfg.thrust_max_01)
        R_d = law.desired_rotation(f_lim, psi_d)
        q_d = law.px4_attitude(R_d)
        return q_d, thrust, tau_d

    def _image_rates(self, p: np.ndarray, seq: int, t_s: float, dt: float | None, restart: bool, roll: float,
                     theta_frd: float, gyro: np.ndarray, eps: float) -> tuple[float, float]:
        """(de_w, de_h) = ds/dt - dp/dt: the box centre's rate by differencing (real dt, clipped,
        low-passed; a new measurement's jump spread over the time since the previous one), the
        setpoint's s_y rate from the gyro (0 on a derivative restart)."""
        cfg = self.cfg
        new_meas = self._seq_prev is not None and seq != self._seq_prev
        if self._e_prev is None:
            dp_x, dp_y = 0.0, 0.0
        else:
            # a new measurement's jump is spread over the time since the previous one (see doc)
            dt_d = max(dt, t_s - self._t_meas) if (new_meas and self._t_meas is not None) else dt
            rmax = cfg.image_rate_max_pxps
            raw_x = _clip((float(p[0]) - self._e_prev[0]) / dt_d, -rmax, rmax) if dt_d > 0 else self._de[0]
            raw_y = _clip((float(p[1]) - self._e_prev[1]) / dt_d, -rmax, rmax) if dt_d > 0 else self._de[1]
            dp_x = law.filtered_derivative(0.0, raw_x * dt, self._de[0], dt, cfg.derivative_filter_s)
            dp_y = law.filtered_derivative(0.0, raw_y * dt, self._de[1], dt, cfg.derivative_filter_s)
        if self._seq_prev is None or new_meas:
            self._t_meas = t_s
        self._seq_prev = seq
        self._e_prev, self._de = (float(p[0]), float(p[1])), (dp_x, dp_y)
        ds_y = 0.0 if restart else law.setpoint_rate(self.camera, roll, theta_frd, gyro, eps)
        return -dp_x, ds_y - dp_y

    def _centre_ray_ned(self, box: np.ndarray, R_frd_ned: np.ndarray) -> np.ndarray:
        """The (unnormalised) NED ray through the box's centre: the line of sight to the target."""
        return pixel_ray_ned(float(box[0] + 0.5 * box[2]), float(box[1] + 0.5 * box[3]), self.camera, R_frd_ned)

    def _closing_speed(self, box: np.ndarray, R_frd_ned: np.ndarray, imu: ImuSample) -> float | None:
        """PX4's velocity along the ray through the box's centre (m/s, + towards it): a static
        target's range shrinks at this rate.  None when PX4 reports no full velocity."""
        v = (imu.vx_ned_mps, imu.vy_ned_mps, imu.vz_ned_mps)
        if any(x is None or not math.isfinite(x) for x in v):
            return None
        ray = self._centre_ray_ned(box, R_frd_ned)
        return float(np.dot(np.asarray(v, dtype=float), ray) / np.linalg.norm(ray))

    def _push(self, estimate: TargetEstimate, state, box: np.ndarray, t_s: float, sc: float, eps: float,
              R_frd_ned: np.ndarray, height, info: dict, imu: ImuSample) -> float:
        """The forward push a_bar: coasting, the last tracked push fading; stand-off, the regulator's
        (bounded so the box stays in the view of a camera that pitches with the push); paper mode,
        the profile's constant push scaled by the timing bound.  Diagnostics go to ``info``."""
        cfg = self.cfg
        if self.mode == "standoff" and cfg.standoff.motion_range:  # the motion range's travel, every tick
            self.standoff.observe_closing_speed(t_s, self._closing_speed(box, R_frd_ned, imu))
        if state == TrackState.COASTING:
            if self._state_last != TrackState.COASTING or self._coast_start is None:
                self._coast_start = t_s - max(0.0, float(estimate.since_update_s))
            t_coast = t_s - self._coast_start
            a_bar = self._last_tracked[0] * math.exp(-t_coast / cfg.coast_decay_s)
            info["t_coast_s"] = t_coast
            if self.coast is not None:  # no advance past the stand-off from the last range (coast.py)
                v = self.coast.speed_mps(imu.vx_ned_mps, imu.vy_ned_mps, self.standoff.v_model)
                a_cap = max(self.coast.bound(t_s, v), -cfg.pitch_accel_mps2 * sc)
                a_bar = min(a_bar, a_cap)
                info.update({"coast_advance_bound_mps2": a_cap, "coast_travel_m": self.coast.travel_m,
                             "coast_allowed_m": self.coast.allowed_m})
        else:
            self._coast_start = None
            if self.mode == "standoff":
                h_px, w_px, key = push.measured_size(estimate, box)
                d_g, d_g_far = push.ground_ranges(cfg.standoff, self.camera, box, R_frd_ned, height[0])
                a_bar, sinfo = self.standoff.step(t_s, h_px, key, w_px, bound_scale=sc, range_ground_m=d_g,
                                                  range_ground_far_m=d_g_far)
                info.update(sinfo)
                if self.coast is not None:  # the range and line of sight a coast may not advance past
                    self.coast.tracked(self.standoff.standoff_m() / sinfo["standoff_rho"], self.standoff.standoff_m(),
                                       self._centre_ray_ned(box, R_frd_ned))
                # a fixed camera pitches with the push: bound it so the box stays in the view
                a_view = push.view_push_max_mps2(self.camera, box, cfg.standoff.view_margin_deg, eps)
                a_bar = min(a_bar, a_view)
                info["a_view_max_mps2"] = a_view
            else:
                a_bar = cfg.pitch_accel_mps2 * sc
                info["push_bound_mps2"] = a_bar
        return a_bar

    def _refused(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust | None:
        """The level command for inputs the law cannot use (attitude, time, gyro or box not finite:
        fallback; no target, LOST, IDLE: level-out), else None.  Keeps the heading it reads."""
        q = np.asarray(imu.q_frd_to_ned, dtype=float)
        if not (math.isfinite(t_s) and q.shape == (4,) and np.all(np.isfinite(q)) and np.linalg.norm(q) > 1e-6):
            self._state_last = None
            return self._level(t_s, "fallback", "imu attitude or time not finite")
        gyro = np.asarray(imu.gyro_frd_radps, dtype=float)
        if gyro.shape != (3,) or not np.all(np.isfinite(gyro)):
            self._state_last = None
            return self._level(t_s, "fallback", "imu gyro not finite", q)
        self._yaw_ned_last = euler_zyx_from_quat(q)[2]
        state = None if estimate is None else estimate.state
        if state is None or state in (TrackState.LOST, TrackState.IDLE):
            self._state_last = state
            self._t_last = t_s
            return self._level(t_s, "level-out", "no target" if state is None else f"target {state.value}", q)
        box = np.asarray(estimate.box_xywh_px, dtype=float)
        if box.shape != (4,) or not np.all(np.isfinite(box)) or box[2] <= 0 or box[3] <= 0:
            self._state_last = None
            return self._level(t_s, "fallback", "target box not finite or empty", q)
        return None

    def _timed_gains(self, estimate: TargetEstimate, state: TrackState, seq: int, t_s: float):
        """The perception timing measured online (a TRACKING frame is a sample) and the paper's gains
        scaled by its bound (:mod:`timing`)."""
        if state == TrackState.TRACKING and seq >= 0 and math.isfinite(estimate.t_s):
            self.timing.observe(t_s, seq, float(estimate.t_s) - float(estimate.since_update_s))
        tb = self.timing.bounds()
        sc = tb.scale
        gains = self.gains if sc >= 1.0 else law.Gains(*(sc * g for g in (
            self.gains.kp_phi, self.gains.kd_phi, self.gains.kp_tau, self.gains.kd_tau, self.gains.kp_psi,
            self.gains.kd_psi)))
        return tb, gains

    def _corrections(self, a: np.ndarray, psi: float, e_w: float, de_w: float, gains, dt, dt_yaw: float,
                     state: TrackState, a_bar: float, info: dict) -> tuple[float, float]:
        """The lateral / vertical corrections of ``a`` (in place) and the desired yaw: held on an
        implausible box, bounded in authority and jerk, bounded and faded while COASTING.
        -> (psi_d, yaw offset)."""
        cfg = self.cfg
        implausible = bool(info.get("aspect_implausible", False))
        if implausible:
            # the box is a part of the target or another object (stand-off's aspect check): its
            # centre is no measurement of the target's, so do not chase it (seen: down to the floor)
            # — the corrections slew to zero and the heading holds until a plausible box returns
            a[1] = a[2] = 0.0
        if cfg.vertical_accel_max_mps2 is not None:  # the vertical channel's own, tighter authority
            a[2] = _clip(float(a[2]), -cfg.vertical_accel_max_mps2, cfg.vertical_accel_max_mps2)
        if self._a_corr is not None and dt is not None and 0.0 < dt <= cfg.derivative_reset_dt_s:
            a[1] = law.slew(self._a_corr[0], float(a[1]), cfg.correction_jerk_max_mps3, dt)
            a[2] = law.slew(self._a_corr[1], float(a[2]), cfg.correction_jerk_max_mps3, dt)
        yaw_max = math.radians(cfg.yaw_rate_max_degps) / cfg.px4_yaw_p
        psi_d = law.desired_yaw(psi, e_w, de_w, gains, dt_yaw, yaw_max)
        yaw_off = math.remainder(psi_d - psi, 2 * math.pi)
        if implausible:
            yaw_off, psi_d = 0.0, psi
        if state == TrackState.COASTING:
            # bounded by the last tracked correction, and fading with the push: a correction held
            # for the whole coast (2 s) would integrate into metres of drift on a stale prediction
            _, ay0, az0, yo0 = self._last_tracked
            fade = math.exp(-info["t_coast_s"] / cfg.coast_decay_s)
            a[1] = min(max(float(a[1]), -abs(ay0)), abs(ay0)) * fade
            a[2] = min(max(float(a[2]), -abs(az0)), abs(az0)) * fade
            yaw_off = min(max(yaw_off, -abs(yo0)), abs(yo0)) * fade
            psi_d = psi + yaw_off
        else:
            self._last_tracked = (a_bar, float(a[1]), float(a[2]), yaw_off)
        self._a_corr = (float(a[1]), float(a[2]))
        return psi_d, yaw_off

    def _step(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust:
        cfg = self.cfg
        refused = self._refused(estimate, imu, t_s)
        if refused is not None:
            return refused
        q = np.asarray(imu.q_frd_to_ned, dtype=float)
        gyro = np.asarray(imu.gyro_frd_radps, dtype=float)
        roll, theta_frd, _ = euler_zyx_from_quat(q)
        state = estimate.state
        box = np.asarray(estimate.box_xywh_px, dtype=float)

        # ---- time step and derivative restarts
        dt = None if self._t_last is None else t_s - self._t_last
        restart = (dt is None or dt > cfg.derivative_reset_dt_s or dt < 0.0 or state != self._state_last)
        if restart:
            self._reset_derivatives()
        self._t_last = t_s
        nominal = 1.0 / cfg.rate_hz
        dt_yaw = nominal if (dt is None or restart) else min(max(dt, 0.0), 2.0 * nominal)

        # ---- image errors (the paper's setpoint, pitch-compensated)
        R_frd_ned = quat_to_rot(q)
        R_enu = rot_frd_ned_to_flu_enu(R_frd_ned)
        # height above ground, once per step: the stand-off's ground range and the altitude guard
        height = altitude.height_above_ground_m(imu.z_ned_m, imu.distance_bottom_m,
                                                tilt_rad(q))
        psi = yaw_of_rot(R_enu)
        eps = self._elevation(box)
        s = law.pitch_compensated_setpoint(self.camera, theta_frd, eps)
        p = estimate.centre_px
        # A reused estimate (the app skips predict while the tracker is busy) shows the box where
        # it was at estimate.t_s: carry it to now with the camera's rotation flow (the gyro), as the
        # tracker's own prediction would, so that it stays consistent with the gyro-based ds_y/dt.
        age = min(max(t_s - float(estimate.t_s), 0.0), cfg.derivative_reset_dt_s) if math.isfinite(estimate.t_s) else 0.0
        if age > 1e-4:
            du, dv = self.camera.rotation_flow_pxps(p[0], p[1], self.camera.gyro_frd_to_cam(gyro))
            p = np.array([p[0] + float(du) * age, p[1] + float(dv) * age])
        e_w, e_h = law.image_errors(s, p)
        # de/dt = ds/dt - dp/dt: the box by differencing (real dt, low-passed), s_y from the gyro
        seq = int(estimate.frame_seq)
        tb, gains = self._timed_gains(estimate, state, seq, t_s)
        sc = tb.scale
        de_w, de_h = self._image_rates(p, seq, t_s, dt, restart, roll, theta_frd, gyro, eps)

        # ---- forward push a_bar
        info: dict = {"timing_rate_hz": tb.rate_hz, "timing_latency_s": tb.latency_s, "timing_delay_s": tb.delay_s,
                      "timing_scale": sc}
        a_bar = self._push(estimate, state, box, t_s, sc, eps, R_frd_ned, height, info, imu)
        self._state_last = state
        self.a_theta = law.complementary_filter(self.a_theta, a_bar, cfg.beta)

        # ---- force, thrust, yaw, attitude
        a = law.body_acceleration(self.a_theta, e_w, de_w, e_h, de_h, gains, cfg.lateral_accel_max_mps2)
        psi_d, yaw_off = self._corrections(a, psi, e_w, de_w, gains, dt, dt_yaw, state, a_bar, info)
        q_d, thrust, tau_d = self._attitude_thrust(a, psi, psi_d, R_enu, imu, height, info, t_s)
        if not (np.all(np.isfinite(q_d)) and math.isfinite(thrust)):
            self._state_last = None
            return self._level(t_s, "fallback", "law produced a non-finite command", q)

        info.update({
            "mode": self.mode, "state": state.value, "e_w_px": e_w, "e_h_px": e_h, "s_y_px": s[1],
            "de_w_pxps": de_w, "de_h_pxps": de_h, "a_bar_mps2": a_bar, "a_theta_mps2": self.a_theta,
            "a_y_mps2": float(a[1]), "a_z_mps2": float(a[2]), "tau_d_N": tau_d, "psi_rad": psi,
            "psi_d_rad": psi_d, "yaw_offset_rad": yaw_off, "theta_frd_rad": theta_frd,
            "tilt_d_deg": math.degrees(tilt_rad(q_d)), "derivative_restart": restart, "estimate_age_s": age,
        })
        return AttitudeThrust(t_s=t_s, q_frd_to_ned=q_d, thrust_01=thrust, source="visual", info=info)
