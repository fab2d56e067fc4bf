"""The visual controller's section (method.md section 3) and its stand-off, altitude-guard and timing parts."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config._base import NonNeg, Pos, Unit, _Section

# --------------------------------------------------------------------------- controller
class StandoffConfig(_Section):
    """Beyond the paper: regulate the approach from the target's apparent size and its growth."""

    target_height_frac: Annotated[float, Field(gt=0.0, le=1.0)] = 0.35  # desired box height / image height
    gain_size_mps2: NonNeg = 4.0  # forward accel per unit of relative size error
    min_time_to_contact_s: Pos = 2.0  # brake when h / (dh/dt) falls below this
    speed_max_mps: Pos = 2.0  # bound on the estimated closing speed
    gain_rate_mps: NonNeg = 4.0  # damping: forward accel per unit of (growth rate / size ratio), 1/s -> m/s^2
    range_error_max: Pos = 4.0  # clip of the normalised range error d/d* - 1 (far away = no bigger push)
    size_noise_px: Pos = 2.0  # std of the measured box height, for the ln-size Kalman filter
    rate_process_noise: Pos = 1.0  # process noise of that filter's growth rate (1/s^3)
    assumed_target_height_m: NonNeg = 0.0  # prior target height for a metric speed bound; 0 = unknown
    accel_filter_s: NonNeg = 0.3  # low-pass on the stand-off push (pitch jitter from a noisy growth rate)
    view_margin_deg: NonNeg = 3.0  # forward push bounded so the pitch keeps the whole box this far inside the view
    # Robustness to a loose / jumpy detector (defaults = off, the behaviour before they existed)
    size_noise_rel: NonNeg = 0.0  # relative std of the measured box height (loose boxes: ~0.1-0.2)
    size_gate_sigma: NonNeg = 0.0  # reject a box height this many sigmas off the ln-size prediction (0 = off)
    size_gate_max_rejects: Annotated[int, Field(ge=1)] = 3  # consecutive rejects -> accept and restart the rate
    size_gate_max_rejects_shrink: Annotated[int, Field(ge=1)] | None = None  # same for a box that shrank ("farther":
                                                                           # the unsafe reading, believed later); None = as above
    aspect_tol: NonNeg = 0.0  # box aspect h/w beyond [1/tol, tol] x its running reference = a part / a wrong box:
                              # not fed to the size filter, and the push may only brake (0 = off)
    aspect_ref_s: Pos = 3.0  # time constant of that reference (viewpoint changes are slow)
    speed_model_leak_per_s: NonNeg = 0.0  # model-free speed bound: v' = a_cmd - leak v, push <= leak v_max + (v_max - v)/1 s; 0 = off
    ground_range: bool = False  # also range the target by where its box's bottom meets flat ground (height from
                                # PX4); the closer of that and the size reading brakes.  Needs assumed_target_height_m

    motion_range: bool = False  # also range a static target by our own travel against its box's growth, 1/h linear
                                # in the distance flown (the closer reading brakes: a box stuck on a part grows
                                # with the target's).  Needs assumed_target_height_m and speed_model_leak_per_s
    motion_range_window_s: Pos = 3.0  # the travel / box-height fit's window
    carry_ground_range: bool = False  # a static target: each ground range (median over motion_range_window_s), carried
                                      # forward by the distance flown towards it since (PX4's velocity), is a reading
                                      # now, and so is the closest of them; with one, a part box held implausible for
                                      # aspect_ref_s is followed.  Needs ground_range and motion_range
    coast_brake_accel_mps2: NonNeg = 0.0  # while COASTING, advance along the last line of sight at most to the
                                          # stand-off from the last range reading, planned to stop at this
                                          # deceleration (companion/control/coast.py); 0 = off.  Needs
                                          # assumed_target_height_m (metres), at most the push bound pitch_accel_mps2

    @model_validator(mode="after")
    def _ranges_need_their_inputs(self) -> "StandoffConfig":
        if self.ground_range and not self.assumed_target_height_m > 0.0:
            raise ValueError("ground_range needs assumed_target_height_m > 0 (the stand-off in metres)")
        if self.motion_range and not (self.assumed_target_height_m > 0.0 and self.speed_model_leak_per_s > 0.0):
            raise ValueError("motion_range needs assumed_target_height_m > 0 and speed_model_leak_per_s > 0 (our speed)")
        if self.carry_ground_range and not (self.ground_range and self.motion_range):
            raise ValueError("carry_ground_range needs ground_range (the readings) and motion_range (a static target)")
        if self.coast_brake_accel_mps2 > 0.0 and not self.assumed_target_height_m > 0.0:
            raise ValueError("coast_brake_accel_mps2 needs assumed_target_height_m > 0 (the ranges in metres)")
        return self


class AltitudeGuardConfig(_Section):
    """A floor and a ceiling above the ground (companion/control/altitude.py): the vertical
    acceleration is bounded so that braking at brake_accel_mps2 stops the vehicle between them."""

    floor_m: NonNeg = 0.5
    ceiling_m: Pos = 2.3
    brake_accel_mps2: Pos = 1.0  # the deceleration the approach to a limit is planned with
    velocity_gain_per_s: Pos = 2.0  # vertical speed error -> acceleration bound

    @model_validator(mode="after")
    def _band(self) -> "AltitudeGuardConfig":
        if not self.floor_m < self.ceiling_m:
            raise ValueError("need floor_m < ceiling_m")
        return self


class TimingConfig(_Section):
    """Rate- and latency-aware bounds (companion/control/timing.py): gains, forward push and
    closing speed scale by delay_tolerated_s / (latency + 1 / (2 rate)), measured online."""

    delay_tolerated_s: Pos = 0.1  # the loop delay the gains are good for (60 Hz + one frame: 25 ms)
    scale_min: Annotated[float, Field(gt=0.0, le=1.0)] = 0.25  # never slower / softer than this
    window_s: Pos = 1.0  # smoothing of the measured rate and latency


STANDOFF_FIELDS_PAPER_READS = ("target_height_frac",)


class ControllerConfig(_Section):
    """The model-free visual controller (method.md section 3)."""

    mode: Literal["paper", "standoff"] = "standoff"
    mass_kg: Pos = 1.3
    # a-bar_theta (0.5 indoor, 5 outdoor): the paper mode's constant forward push, and in stand-off
    # mode the bound on the regulated push (forward and backward): one field for one quantity
    pitch_accel_mps2: NonNeg = 0.5
    beta: Unit = 0.15  # complementary filter on the forward acceleration
    # The image PD gains of whichever mode flies (defaults: the paper's, method.md section 3)
    kp_phi: NonNeg = 0.05  # lateral, on e_w (px) -> m/s^2
    kd_phi: NonNeg = 0.001
    kp_tau: NonNeg = 0.08  # vertical, on e_h
    kd_tau: NonNeg = 0.00025
    kp_psi: NonNeg = 0.095  # yaw, on e_w
    kd_psi: NonNeg = 0.0004
    # PX4's MPC_THR_HOVER.  None (the default): read from PX4 at connect (MAVSDK's param plugin);
    # a value pins it (a warning at connect when PX4's differs by more than 0.05).  Unpinned and
    # unreadable: the app does not start (exit 2): a wrong hover thrust climbs or sinks in OFFBOARD.
    hover_thrust_01: Annotated[float, Field(gt=0.0, lt=1.0)] | None = None
    thrust_min_01: Unit = 0.1
    thrust_max_01: Unit = 0.9
    tilt_max_deg: Annotated[float, Field(gt=0.0, le=60.0)] = 25.0
    yaw_rate_max_degps: Annotated[float, Field(gt=0.0, le=400.0)] = 60.0
    rate_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = 100.0  # setpoint loop
    derivative_filter_s: NonNeg = 0.05  # low-pass time constant on the image-error derivatives
    coast_decay_s: Pos = 0.5  # forward push decays with this time constant while coasting
    lateral_accel_max_mps2: Pos = 3.0  # bound on the lateral / vertical correction
    px4_yaw_p: Pos = 2.8  # PX4 MC_YAW_P: turns the yaw offset psi_d - psi into a yaw rate (rate limit)
    derivative_reset_dt_s: Pos = 0.25  # a gap longer than this restarts the error derivatives
    # Beyond the paper: where the target should sit.  The image setpoint is the ray at elevation
    # target_elevation_deg from the horizontal (negative = below the drone), with the camera's pitch
    # theta + mount: s_y = c_y + f_y tan(theta + mount - elevation).  0 = the paper (target on the horizon).
    target_elevation_deg: Annotated[float, Field(ge=-60.0, le=30.0)] = 0.0
    image_rate_max_pxps: Pos = 1.0e9  # bound on the box-centre rate in the error derivatives (a box jump is no motion)
    correction_jerk_max_mps3: Pos = 1.0e9  # slew limit on the lateral / vertical corrections (thrust slew)
    vertical_accel_max_mps2: Pos | None = None  # bound on the vertical correction alone; None = lateral_accel_max_mps2
    standoff: StandoffConfig = StandoffConfig()
    altitude: AltitudeGuardConfig = AltitudeGuardConfig()
    timing: TimingConfig = TimingConfig()

    @model_validator(mode="after")
    def _thrust_range(self) -> "ControllerConfig":
        if not self.thrust_min_01 < self.thrust_max_01:
            raise ValueError("need thrust_min_01 < thrust_max_01")
        if self.hover_thrust_01 is not None and not self.thrust_min_01 < self.hover_thrust_01 < self.thrust_max_01:
            raise ValueError("need thrust_min_01 < hover_thrust_01 < thrust_max_01")
        return self

    @model_validator(mode="after")
    def _coast_brake_within_the_push(self) -> "ControllerConfig":
        """A stop planned harder than the push may ask for (its bound, pitch_accel_mps2) overshoots."""
        if self.standoff.coast_brake_accel_mps2 > self.pitch_accel_mps2:
            raise ValueError(f"controller.standoff.coast_brake_accel_mps2 = {self.standoff.coast_brake_accel_mps2} exceeds"
                             f" the push bound controller.pitch_accel_mps2 = {self.pitch_accel_mps2}")
        return self

    @model_validator(mode="after")
    def _every_field_acts(self) -> "ControllerConfig":
        """The paper mode reads nothing of [controller.standoff] but the stand-off box height (the
        flying-height setpoint scales with it): another value there would be silently ignored."""
        if self.mode == "paper":
            ignored = [k for k in StandoffConfig.model_fields if k not in STANDOFF_FIELDS_PAPER_READS
                       and getattr(self.standoff, k) != StandoffConfig.model_fields[k].default]
            if ignored:
                raise ValueError(f'controller.mode = "paper" ignores controller.standoff.{", controller.standoff.".join(ignored)}'
                                 ' (remove them, or fly mode = "standoff")')
        return self
