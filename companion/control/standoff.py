"""Stand-off approach from the camera alone (beyond the paper).

The paper's constant forward push a_bar never stops approaching.  Here a_bar becomes a regulator
on what a monocular camera measures without knowing the target's size:

* its apparent height h (px) against the stand-off height h* = target_height_frac * H:
  rho = h / h*, so that d / d* = 1 / rho (d = range, d* = stand-off range, both unknown);
* its rate of growth eta = d ln h / dt (1/s) = closing speed / range = 1 / time-to-contact.

A PD on the normalised range error e = d/d* - 1 = 1/rho - 1 (de/dt = -eta/rho),
a = k_s e - k_r eta / rho, is exactly a velocity loop on eta with the reference
eta* = (k_s / k_r)(1 - rho) (i.e. dd/dt = -(k_s/k_r)(d - d*)), so the bounds go on the reference:

    eta* = clip((k_s / k_r)(1 - rho), -1/TTC_min, min(1/TTC_min, v_max / d_hat))
    a_bar = k_r (eta* - eta) / max(rho, 0.5)           (k_s: gain_size_mps2, k_r: gain_rate_mps)

clipped to +-accel_max_mps2 (the controller's pitch_accel_mps2: the mission's forward push is
the stand-off push's bound) and low-passed (accel_filter_s): the time to contact never drops below TTC_min in steady approach,
and with a prior target height the closing speed stays below v_max.  d_hat = f_y H_assumed / h is
used only when ``assumed_target_height_m`` > 0 (e.g. 1.7 m for a person); without it the speed is
bounded in relative terms by the time-to-contact limit alone.  rho is floored at
1 / (1 + range_error_max) so a tiny far box does not ask for an unbounded push.  ln h and eta come
from a small constant-velocity Kalman filter on ln h fed with the chosen detection's height, so the rate is
not a raw difference of noisy boxes.  With a prior target height its prediction carries the known
part of d eta / dt = a_c / d_hat + eta^2 (a_c: the forward acceleration the controller commanded):
a smooth (low process noise) filter lags the closing speed the drone's own push builds, and the
approach overshot the stand-off by that lag (oracle occlusion seed 1: 6.7 m wanted, 5.2 m reached).  Units: m/s^2 out, forward along body x (FLU).

Robustness to a loose, jumpy detector (beyond the first version; each off at its default):

* the measured height's noise is ``size_noise_px`` plus a relative part ``size_noise_rel`` (a
  detector's box is off by a fraction of its size, not by a few pixels);
* a height more than ``size_gate_sigma`` innovation sigmas off the filter's prediction is a box
  jump, not motion: it is not fed to the filter (a too-small box would read as "far and receding"
  and ask for full push); ``size_gate_max_rejects`` in a row are taken as a real change: the
  filter restarts on the new size with an unknown (zero-mean) rate; a box that shrank reads as
  "farther", the unsafe direction, and may need more (``size_gate_max_rejects_shrink``);
* a box whose aspect h / w leaves [1/aspect_tol, aspect_tol] times its running reference (time
  constant aspect_ref_s, set by the first box) is a part of the target or another object (the
  embedded detector near the bin: 26 x 116 px or 72 x 72 px where the bin was 98 x 189): its
  height is not fed to the filter and the push brakes the commanded speed (v_m below) to zero,
  until the aspect is plausible again;
* ``ground_range`` (needs ``assumed_target_height_m``): the target stands on the ground, so the
  ray through its box's bottom centre meets the ground at its range, d_g = height x (horizontal /
  vertical part of the ray) from the vehicle's height above the ground and attitude: a range that
  does not depend on the box's height.  The regulator uses rho = max(rho_size, d*_m / d_g) (d*_m =
  f_y H_assumed / h*, the stand-off in metres): the closer reading.  The embedded detector's box on
  a walker misses the head (~20 % short: size range 15-25 % long, the approach went to 3.4-4.0 m of
  a 6.7 m stand-off and into the trees in occlusion seeds 0, 1) while its bottom is on the feet
  (ground range within 5 % of the truth there);
* a speed bound that does not trust the box at all: v_m, the integral of the forward acceleration
  the controller itself commanded (``observe_accel``), leaking at ``speed_model_leak_per_s`` (a
  conservative drag: lower leak = higher v_m = earlier cap), and the push is capped at
  leak v_max + (v_max - v_m) / 1 s (and, backing off, at -leak v_max - (v_max + v_m) / 1 s), so the
  commanded speed never runs past +-v_max whatever the box says;
* ``motion_range`` (a static target: indoor's bin, table, TV): a box stuck on a part of the target
  (the tracker's scale frozen: corridor seed 2, IoU 0.09, 48 px where the bin was 366 px) reads far
  by its size and by its bottom, and the approach crept on to 1.6 m of a ~3 m stand-off; but the
  part grows with our approach as the whole does.  :class:`MotionRange` fits 1/h against the
  distance we flew towards the target and reads d = (1/h) / (-slope); the regulator takes the
  closest of the readings.  The distance flown is PX4's velocity along the line of sight to the
  box's centre, integrated (``observe_closing_speed``); without PX4's velocity, the integral of
  v_model.  v_model is a deliberately high speed (its leak is below the drag, for the speed bound):
  as travel it over-reads our approach, and the range with it (d scales with s), so the approach
  went on inside the stand-off (corridor seed 8: 12.2 m of travel for 9.8 m flown; seed 2 stopped
  at 2.2 m of ~3.2 m);
* ``carry_ground_range`` (a static target, PX4's velocity): :class:`ranging.CarriedRange`, every
  ground reading of the whole box (its farthest, the bottom ``size_noise_px`` higher: a far
  reading errs by metres per pixel, and carrying the readings themselves stopped corridor seeds 3
  and 4 at 4.3 / 4.5 m of a ~3.4 m stand-off) carried forward by the distance flown since, the
  closest of them a reading now: it still ranges when the box no longer can (its scale frozen on a
  part, all readings "far": corridor seed 8 flew into the bin).  With such a reading, a box of implausible
  aspect held for ``aspect_ref_s`` is followed (a part the tracker keeps), no longer braked on for
  the rest of the flight (corridor seed 6 hovered 8 m short).  With PX4's velocity (motion_range),
  the growth rate the damping uses is at least PX4's closing speed over the closest reading's range:
  a frozen box reads no growth, and the approach on the carried range alone swung through the
  stand-off (0.2-1.6 x of it in tests/test_control_standoff.py).
"""

from __future__ import annotations

import math

import numpy as np

from companion.control.ranging import CarriedRange, MotionRange
from companion.control.sizefilter import LogSizeFilter

RHO_GAIN_MIN = 0.5
# the growth-rate feed-forward's guards: a box that fills the view (d_hat -> 0) or a wild rate
# estimate must not drive the filter's prediction by themselves
D_FF_MIN_M = 0.5
ETA_FF_MAX_1PS = 2.0
GROUND_MIN_DEPRESSION_DEG = 2.0  # a ray flatter than this meets the ground too far (and too noisily) away


def pixel_ray_ned(u_px: float, v_px: float, camera, R_frd_to_ned: np.ndarray) -> np.ndarray:
    """The (unnormalised) NED direction of the ray through pixel (u, v) of ``camera``."""
    return np.asarray(R_frd_to_ned, dtype=float) @ camera.R_cam_to_frd @ np.array(
        [(u_px - camera.cx_px) / camera.fx_px, (v_px - camera.cy_px) / camera.fy_px, 1.0])


def ground_range_m(u_px: float, v_px: float, camera, R_frd_to_ned: np.ndarray, height_m: float | None,
                   min_depression_deg: float = GROUND_MIN_DEPRESSION_DEG) -> float | None:
    """Horizontal range (m) to where the ray through pixel (u, v) -- the box's bottom centre, the
    target's feet -- meets flat ground ``height_m`` below the camera; None when the height is
    unknown or the ray is less than ``min_depression_deg`` below the horizon (far: no range)."""
    if height_m is None or not (math.isfinite(height_m) and height_m > 0.0):
        return None
    ray = pixel_ray_ned(u_px, v_px, camera, R_frd_to_ned)
    n = float(np.linalg.norm(ray))
    if not (n > 0.0) or ray[2] / n < math.sin(math.radians(min_depression_deg)):  # NED: z down
        return None
    return float(height_m * math.hypot(ray[0], ray[1]) / ray[2])


class StandoffRegulator:
    """a_bar (m/s^2, forward) from the target's apparent height; see the module doc."""

    def __init__(self, cfg, image_height_px: int, fy_px: float, accel_max_mps2: float):
        self.cfg = cfg
        self.accel_max_mps2 = float(accel_max_mps2)  # controller.pitch_accel_mps2
        self.h_star_px = cfg.target_height_frac * float(image_height_px)
        self.fy_px = float(fy_px)
        self.filter = LogSizeFilter(cfg.rate_process_noise)
        # the speed model survives resets (a re-acquisition does not stop the vehicle)
        self.v_model = 0.0  # integral of the commanded forward acceleration (m/s), see observe_accel
        self.a_fwd_mps2 = 0.0  # the newest commanded forward acceleration (the size filter's feed-forward)
        self._t_acc: float | None = None
        self.travel_m = 0.0  # the integral of v_model: how far we flew forwards (without PX4's velocity)
        self.closed_m = 0.0  # the integral of PX4's velocity along the line of sight (the motion range's s)
        self._v_close: float | None = None  # the newest closing speed PX4's velocity gave (None: none reported)
        self._t_close: float | None = None
        self._travel_source: str | None = None  # which travel the motion range's window holds
        self.motion = MotionRange(cfg.motion_range_window_s)
        self.carried = CarriedRange(cfg.motion_range_window_s)
        self.reset()

    def reset(self) -> None:
        self.filter.reset()
        self._last_key = None
        self._a: float | None = None
        self._t: float | None = None
        self._rejects = 0
        self._log_aspect_ref: float | None = None
        self._implausible = False
        self.motion.reset()  # a re-acquired box may hold another part of the target
        self.carried.reset()  # ... or another object
        self._t_implausible: float | None = None  # since when the box's aspect has been implausible

    def observe_accel(self, t_s: float, a_fwd_mps2: float) -> None:
        """The forward (heading-frame) acceleration the controller commanded at t_s, after its limits:
        integrated, with the configured leak, into v_model."""
        leak = self.cfg.speed_model_leak_per_s
        if math.isfinite(a_fwd_mps2):
            self.a_fwd_mps2 = float(a_fwd_mps2)
        if self._t_acc is not None and leak > 0.0 and math.isfinite(a_fwd_mps2):
            dt = max(t_s - self._t_acc, 0.0)
            self.travel_m += dt * self.v_model
            if dt <= 0.1:
                self.v_model += dt * (a_fwd_mps2 - leak * self.v_model)
            else:  # a gap (no command of ours was flying): drag alone
                self.v_model *= math.exp(-leak * dt)
        self._t_acc = t_s

    def observe_closing_speed(self, t_s: float, v_close_mps: float | None) -> None:
        """PX4's velocity along the line of sight to the target at t_s (m/s, + closing; None: PX4
        reports no velocity, or there is no line of sight): integrated (trapezoid) into closed_m,
        the motion range's travel while it keeps coming."""
        if v_close_mps is None or not math.isfinite(v_close_mps):
            self._v_close = self._t_close = None
            self.carried.reset()  # its readings were carried by closed_m, which now misses our travel
            return
        if self._v_close is not None and self._t_close is not None and t_s > self._t_close:
            self.closed_m += (t_s - self._t_close) * 0.5 * (self._v_close + float(v_close_mps))
        self._v_close, self._t_close = float(v_close_mps), t_s

    def _travel(self) -> float:
        """The motion range's s: closed_m while PX4's velocity comes, else the speed model's travel_m;
        a change of source restarts the fit (the two integrals do not share an origin)."""
        source = "px4" if self._v_close is not None else "model"
        if source != self._travel_source:
            self.motion.reset()
            self._travel_source = source
        return self.closed_m if source == "px4" else self.travel_m

    def _aspect_plausible(self, t_s: float, h_px: float, w_px: float | None) -> bool:
        c = self.cfg
        if c.aspect_tol <= 0.0 or w_px is None or not (w_px > 0.0 and h_px > 0.0):
            return True
        la = math.log(h_px / w_px)
        if self._log_aspect_ref is None:
            self._log_aspect_ref, self._t_aspect = la, t_s
            return True
        ok = abs(la - self._log_aspect_ref) <= math.log(max(c.aspect_tol, 1.0 + 1e-9))
        if ok:  # follow slow viewpoint changes with plausible boxes only
            k = min(1.0, max(0.0, t_s - self._t_aspect) / c.aspect_ref_s)
            self._log_aspect_ref += k * (la - self._log_aspect_ref)
            self._t_implausible = None
        elif self._t_implausible is None:
            self._t_implausible = t_s
        elif c.carry_ground_range and self.carried.ready and t_s - self._t_implausible >= c.aspect_ref_s:
            # the tracker has held this part for aspect_ref_s: follow it -- its size reads far, but the
            # range carried from the whole box's ground readings stops the approach (corridor seed 6
            # hovered 8 m short, braking on a part for the rest of the flight)
            self._log_aspect_ref, self._t_implausible, ok = la, None, True
            self.motion.reset()  # another part: another line of 1/h
        self._t_aspect = t_s
        return ok

    def _growth_feed_forward(self) -> float:
        """d eta / dt (1/s^2) that the kinematics predict before the box shows it: eta = v_c / d, so
        d eta / dt = a_c / d + eta^2 (a_c: the closing acceleration, here the forward acceleration
        the controller itself commanded; the target's own acceleration stays unknown).  Needs the
        range d_hat = f_y H / h, so only with ``assumed_target_height_m`` > 0; 0 otherwise."""
        f, H = self.filter, self.cfg.assumed_target_height_m
        if not (f.ready and H > 0.0):
            return 0.0
        eta = min(max(float(f.x[1]), -ETA_FF_MAX_1PS), ETA_FF_MAX_1PS)
        d_hat = self.fy_px * H / math.exp(float(f.x[0]))
        return self.a_fwd_mps2 / max(d_hat, D_FF_MIN_M) + eta * eta

    def _d_star_m(self) -> float:
        """The stand-off in metres: the range at which a target of the prior height fills h*."""
        return self.fy_px * self.cfg.assumed_target_height_m / self.h_star_px

    def standoff_m(self) -> float:
        """The stand-off in metres (:meth:`_d_star_m`; 0 without a prior target height)."""
        return self._d_star_m()

    def _closest_reading(self, t_s: float, rho_size: float, range_ground_m: float | None,
                         range_ground_far_m: float | None = None) -> tuple:
        """rho (= d*/d) of the closest range reading: the size's, the ground's, the motion range's and
        the carried one's, each where configured and available -> (rho, rho_ground, d_motion_m,
        d_carried_m); feeds the carried range with this step's ground reading."""
        c = self.cfg
        d_star_m = self._d_star_m()
        rho_ground = math.nan
        if c.ground_range and range_ground_m is not None and range_ground_m > 0.0 and c.assumed_target_height_m > 0.0:
            rho_ground = d_star_m / range_ground_m
        # the closer of the two readings: a box cut short (head or feet missed) reads "far" by size
        # but not by where its bottom meets the ground; a box cut at the bottom reads far by both
        rho = max(rho_size, rho_ground) if math.isfinite(rho_ground) else rho_size
        d_m = math.nan
        if c.motion_range and c.assumed_target_height_m > 0.0:
            d_m = self.motion.range_m(self._travel())
            if math.isfinite(d_m):
                rho = max(rho, d_star_m / d_m)
        d_carried = math.nan
        if c.carry_ground_range and self._v_close is not None:  # carried by PX4's velocity only (module doc)
            if math.isfinite(rho_ground) and not self._implausible:  # a ground reading of the whole box
                # carried: the farthest the reading may be -- a carried error stays for the flight, and
                # the nearest readings are the sharpest (a pixel is metres far away, centimetres near)
                far = range_ground_m if range_ground_far_m is None else range_ground_far_m
                self.carried.add(t_s, self.closed_m, float(far))
            d_carried = self.carried.range_m(self.closed_m)
            if math.isfinite(d_carried):
                rho = max(rho, d_star_m / d_carried)
        return rho, rho_ground, d_m, d_carried

    def _measure(self, t_s: float, h_px: float, key, w_px: float | None, u: float) -> bool:
        """The size filter's step on this box height: an update on a new, plausible, in-gate measurement
        (and a motion-range sample), else a prediction.  -> whether the measurement was gated out."""
        c = self.cfg
        gated = False
        if key != self._last_key or not self.filter.ready:
            self._last_key = key
            self._implausible = not self._aspect_plausible(t_s, h_px, w_px)
            if self._implausible and self.filter.ready:
                gated = True
            elif (c.size_gate_sigma > 0.0 and self.filter.ready
                    and self.filter.innovation(t_s, h_px, c.size_noise_px, c.size_noise_rel, u) > c.size_gate_sigma):
                self._rejects += 1
                gated = True
                shrink = math.log(max(h_px, 1.0)) < float(self.filter.x[0])
                n_max = c.size_gate_max_rejects
                if shrink and c.size_gate_max_rejects_shrink is not None:
                    n_max = c.size_gate_max_rejects_shrink  # "farther" would speed us up: believe it later
                if self._rejects >= n_max:  # a real change of size: restart on it
                    self.filter.reset()
                    self._rejects, gated = 0, False
            else:
                self._rejects = 0
            if gated:
                self.filter.predict(t_s, u)
                if self._implausible:
                    self._rejects = 0
            else:
                self.filter.update(t_s, h_px, c.size_noise_px, c.size_noise_rel, u)
                if c.motion_range:
                    self.motion.add(t_s, self._travel(), h_px)
        else:
            self.filter.predict(t_s, u)
        return gated

    def _bounded(self, t_s: float, a: float, v_max: float) -> tuple[float, float]:
        """The push ``a`` after the part-box brake, the box-free speed bound and the ramp filter.
        -> (push, the speed bound's push limit)."""
        c = self.cfg
        if self._implausible:
            # not the whole target: never push on it, and brake the speed we commanded ourselves
            # (v_model, box-free) to zero in ~1 s — a zero push alone coasts on (little drag)
            a = min(a, -max(self.v_model, 0.0) / 1.0)
        a_speed = math.inf
        if c.speed_model_leak_per_s > 0.0:  # the box-free speed bound (module doc)
            a_speed = c.speed_model_leak_per_s * v_max + (v_max - self.v_model) / 1.0
            a = min(max(a, -c.speed_model_leak_per_s * v_max - (v_max + self.v_model)), a_speed)
        if c.accel_filter_s > 0.0:
            if self._a is None or self._t is None:
                # the push starts from zero and ramps in over accel_filter_s: no pitch jolt on the
                # first tick after OFFBOARD engages or after a reset (measured: -6 deg before this)
                self._a, self._t = 0.0, t_s
            k = min(1.0, max(0.0, t_s - self._t) / (c.accel_filter_s + 1e-12))
            a = self._a + k * (a - self._a)
        self._a, self._t = a, t_s
        return a, a_speed

    def step(self, t_s: float, h_px: float, key, w_px: float | None = None, bound_scale: float = 1.0,
             range_ground_m: float | None = None, range_ground_far_m: float | None = None) -> tuple[float, dict]:
        """``h_px``: the newest measured box height; ``key`` changes when it is a new measurement
        (the frame sequence number): otherwise the filter only predicts.  ``bound_scale`` (0..1,
        :mod:`companion.control.timing`) scales the push bound and the closing-speed bounds.
        ``range_ground_m``: the flat-ground range to the box's bottom (:func:`ground_range_m`), read
        only with ``ground_range`` on (see the module doc); ``range_ground_far_m``: the same with the
        bottom ``size_noise_px`` higher, the one ``carry_ground_range`` carries (default: the reading)."""
        c = self.cfg
        v_max = c.speed_max_mps * bound_scale
        a_max = self.accel_max_mps2 * bound_scale
        u = self._growth_feed_forward()
        gated = self._measure(t_s, h_px, key, w_px, u)
        h = math.exp(float(self.filter.x[0]))
        eta = float(self.filter.x[1])
        rho_size = h / self.h_star_px
        rho, rho_ground, d_m, d_carried = self._closest_reading(t_s, rho_size, range_ground_m, range_ground_far_m)
        if c.motion_range and self._v_close is not None and c.assumed_target_height_m > 0.0:
            # a static target closes at PX4's speed over its range: the faster of that rate (at the
            # closest reading) and the box's damps -- a box that stopped growing (its scale frozen)
            # reads no closing rate at all, and the approach on the carried range swung through it
            d_closest_m = self._d_star_m() / rho
            eta = max(eta, self._v_close / max(d_closest_m, D_FF_MIN_M))
        rho = max(rho, 1.0 / (1.0 + c.range_error_max))
        e = 1.0 / rho - 1.0
        lam = c.gain_size_mps2 / max(c.gain_rate_mps, 1e-6)
        eta_lim = bound_scale / c.min_time_to_contact_s
        eta_hi = eta_lim
        v_hat = math.nan
        if c.assumed_target_height_m > 0.0:
            d_hat = self.fy_px * c.assumed_target_height_m / h
            v_hat = eta * d_hat
            eta_hi = min(eta_hi, v_max / d_hat)
        eta_ref = min(max(lam * (1.0 - rho), -eta_lim), eta_hi)
        # 1/rho turns the 1/TTC error into a speed error (d = d*/rho); floored at rho = 0.5, or far
        # away a small box's noisy growth rate would be amplified into pitch jitter
        a = c.gain_rate_mps * (eta_ref - eta) / max(rho, RHO_GAIN_MIN)
        a = min(max(a, -a_max), a_max)
        a, a_speed = self._bounded(t_s, a, v_max)
        info = {"standoff_rho": rho, "standoff_rho_size": rho_size, "standoff_rho_ground": rho_ground,
                "range_motion_m": d_m, "motion_travel_source": self._travel_source, "range_carried_m": d_carried,
                "range_ground_m": range_ground_m if range_ground_m is not None else math.nan,
                "standoff_e": e, "eta_1ps": eta,
                "ttc_s": (1.0 / eta) if eta > 1e-6 else math.inf, "closing_speed_mps": v_hat, "eta_ref_1ps": eta_ref,
                "a_bar_mps2": a, "v_model_mps": self.v_model, "a_speed_max_mps2": a_speed,
                "size_gated": gated, "aspect_implausible": self._implausible, "push_bound_mps2": a_max,
                "closing_speed_bound_mps": v_max, "ttc_min_s": c.min_time_to_contact_s / max(bound_scale, 1e-9)}
        return a, info
