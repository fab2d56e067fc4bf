"""Profiles: every parameter of the paper plus what a product needs, validated by Pydantic.

A profile is a TOML file under ``profiles/`` (``indoor``, ``outdoor``) or anywhere else.  It may
``extends = "indoor"`` (a name or a path relative to the file); the child's tables are merged
into the parent's recursively, keys in the child win.  Unknown keys are rejected everywhere.
Units are in the field names; ranges are checked.  Sources of the paper's values are in
``../shared/design/method.md`` (section numbers in the comments of the shipped profiles).

Loading raises :class:`ProfileError` whose ``errors`` list holds ``(dotted.field.path, reason)``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

NonNeg = Annotated[float, Field(ge=0.0)]
Pos = Annotated[float, Field(gt=0.0)]
Unit = Annotated[float, Field(ge=0.0, le=1.0)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


# --------------------------------------------------------------------------- link / autopilot
class LinkConfig(_Section):
    """The MAVLink link to PX4 through MAVSDK."""

    connect_url: str = "udpin://0.0.0.0:14540"  # udpin://, udpout://, serial:///dev/ttyX:921600
    autopilot_timeout_s: Pos = 10.0  # wait this long for a PX4 heartbeat at start-up
    telemetry_rate_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = 200.0  # attitude, rates, IMU
    telemetry_stale_s: Pos = 0.2  # newest attitude / rate sample older than this = stale
    heartbeat_lost_s: Pos = 3.0  # MAVSDK's own disconnect detection (fixed at 3 s by MAVSDK)
    command_timeout_s: Pos = 3.0  # offboard start / stop / arm calls

    @model_validator(mode="after")
    def _url_scheme(self) -> "LinkConfig":
        if not self.connect_url.startswith(("udpin://", "udpout://", "udp://", "tcpin://", "tcpout://", "tcp://", "serial://")):
            raise ValueError(f"connect_url {self.connect_url!r}: scheme must be udpin://, udpout://, tcp*:// or serial://")
        return self


# --------------------------------------------------------------------------- camera
class CameraConfig(_Section):
    """Pinhole camera fixed to the body.  Method.md section 4: Arducam IMX477 at 544x960, 60 Hz."""

    source: str = "/dev/video0"  # /dev/videoN, "gst:<pipeline>", a video file, an image folder, "sim://host:port"
    width_px: Annotated[int, Field(gt=0, le=8192)] = 960
    height_px: Annotated[int, Field(gt=0, le=8192)] = 544
    rate_hz: Annotated[float, Field(gt=0.0, le=1000.0)] = 60.0
    fx_px: Pos = 600.0
    fy_px: Pos = 600.0
    cx_px: NonNeg = 480.0
    cy_px: NonNeg = 272.0
    # Camera optical axis pitched UP from the body x axis (positive = looking up), degrees.
    mount_pitch_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 0.0
    stale_s: Pos = 0.5  # no new frame for this long = camera loss

    @model_validator(mode="after")
    def _principal_point_inside(self) -> "CameraConfig":
        if not (0 <= self.cx_px <= self.width_px):
            raise ValueError("cx_px must lie inside the image width")
        if not (0 <= self.cy_px <= self.height_px):
            raise ValueError("cy_px must lie inside the image height")
        return self


# --------------------------------------------------------------------------- perception
class PerceptionConfig(_Section):
    """The class-agnostic detector (method.md section 1)."""

    backend: Literal["embedded", "fastsam", "onnx", "oracle"] = "embedded"
    weights_path: str = ""  # fastsam: .pt / .safetensors; onnx: .onnx (relative to the profile file)
    model_size: Literal["s", "x"] = "s"
    input_width_px: Annotated[int, Field(gt=0, le=4096)] = 960  # network / proposal input
    input_height_px: Annotated[int, Field(gt=0, le=4096)] = 544
    feature_input_width_px: Annotated[int, Field(gt=0, le=4096)] = 320  # embedded backbone input (= shipped profiles)
    feature_input_height_px: Annotated[int, Field(gt=0, le=4096)] = 192
    proposal_long_side_px: Annotated[int, Field(ge=32, le=4096)] = 480  # embedded: proposal search scale
    masked_crop: bool = True  # embedded: re-feed the masked copy as a crop of box + margin (same call)
    masked_crop_margin_px: Annotated[int, Field(ge=0, le=4096)] = 64  # ... margin in backbone-input px
    # embedded, mask box given: full-frame proposals every N-th frame, only the gate's region between
    full_search_every: Annotated[int, Field(ge=1, le=1000)] = 5
    live_region: bool = True  # embedded, between full searches: live backbone pass on the gate region only
    score_threshold: Unit = 0.25
    nms_iou_threshold: Unit = 0.7
    max_detections: Annotated[int, Field(gt=0, le=100000)] = 300
    masked_refeed: bool = True  # the paper's target-masked second image in the same batch
    device: str = "cpu"  # "cpu", "cuda", "cuda:0"
    threads: Annotated[int, Field(ge=0, le=256)] = 1  # torch threads (= shipped profiles), 0 = leave torch's default
    oracle_noise_px: NonNeg = 2.0  # oracle backend: std of the noise added to the true box


# --------------------------------------------------------------------------- tracker
class EkfConfig(_Section):
    """Constant-velocity box EKF with gyro compensation (method.md section 2)."""

    q_diag: Annotated[list[NonNeg], Field(min_length=6, max_length=6)] = [0.01, 0.01, 0.01, 0.01, 0.1, 0.1]
    r_diag: Annotated[list[Pos], Field(min_length=4, max_length=4)] = [0.5, 0.5, 0.5, 0.5]
    initial_velocity_var_px2ps2: Pos = 100.0
    use_gyro: bool = True
    q_reference_dt_s: Pos = 0.01  # Q is given per step of this length (the paper's 100 Hz IMU rate)
    max_step_s: Pos = 0.02  # longer predictions are split into sub-steps (flow integration)


class TrackerConfig(_Section):
    """The multi-layered tracker (method.md section 2)."""

    lambda_iou: NonNeg = 3.0
    lambda_ekf: NonNeg = 3.0
    lambda_map: NonNeg = 4.0
    memory_alpha: Unit = 0.9  # F_mem <- alpha F_mem + (1 - alpha) F_target
    accept_score_min: NonNeg = 1.0  # best combined score below this: no association this frame
    reacquire_score_min: NonNeg = 2.4  # while coasting, a box must score this much to re-acquire
    coast_timeout_s: Pos = 2.0  # coasting longer than this = lost
    gate_centre_factor: NonNeg = 3.0  # candidate boxes: centre within this many box sizes of the prediction
    # Beyond the paper: the pixel template layer (companion/tracking/template.py) that refines the
    # loose proposals.  lambda_template = 0 and template_carry = false switch it off.
    lambda_template: NonNeg = 0.0  # weight of IOU(template box, b) in the combined score
    template_backend: Literal["ncc", "csrt", "nanotrack", "off"] = "ncc"  # csrt needs opencv-contrib (else ncc)
    # nanotrack: OpenCV's TrackerNano with the user's NanoTrack V2 ONNX files (*backbone*.onnx and
    # *head*.onnx) in this folder (~ expanded; a relative path is taken from the working directory)
    template_weights_dir: str = ""
    template_blend: Unit = 0.5  # weight of the chosen proposal in the fused box (1 = proposal only)
    template_fuse_min_iou: Unit = 0.3  # blend only when the proposal and the template agree this much
    template_min_conf: Unit = 0.5  # template estimates below this confidence are ignored
    template_carry: bool = False  # while TRACKING, the template's box stands in for a missing proposal
    template_learn_rate: Unit = 0.1  # ncc: template <- (1 - r) template + r patch
    template_search_factor: Pos = 3.0  # ncc: search window side, in box sizes
    template_reinit_iou: Unit = 0.6  # csrt: re-initialise on the fused box below this IOU with its own
    # Template-led association: while TRACKING with a confident template, only proposals that agree
    # with it (IOU >= template_fuse_min_iou) may be chosen (they correct its scale); a disagreeing
    # proposal may take over only after the template has found no agreeing proposal for
    # template_lead_patience_s, and then only at reacquire_score_min (appearance-gated re-detection).
    template_lead: bool = False
    template_lead_patience_s: NonNeg = 0.5
    # Beyond the paper: the learned-online layer (companion/tracking/learned.py), a correlation filter
    # on the backbone's features of a search window.  While it sees the target (peak-to-sidelobe
    # ratio >= dcf_psr_min) it scores boxes (lambda_dcf * IOU(b_dcf, b)) and places the box; the state
    # is TRACKING only when it sees the target where the box is (else COASTING).  lambda_dcf = 0: off.
    lambda_dcf: NonNeg = 0.0
    dcf_psr_min: NonNeg = 10.0
    # lambda_ekf when the tracker has had no gyro (None = lambda_ekf): on video without rate input
    # the constant-velocity prediction alone is a weak cue (companion eval --ablation shows it).
    lambda_ekf_no_gyro: NonNeg | None = None
    ekf: EkfConfig = EkfConfig()

    @model_validator(mode="after")
    def _every_field_acts(self) -> "TrackerConfig":
        """A field only another template backend reads, set to anything but its default, would be
        silently ignored: refuse it (a layer switched off -- backend "off", a weight 0 -- is not an
        error: the ablation switches layers off on any profile)."""
        unread = []
        if self.template_backend in ("csrt", "nanotrack"):
            unread += ["template_learn_rate", "template_search_factor"]
        if self.template_backend == "ncc":
            unread += ["template_reinit_iou"]
        if self.template_backend in ("ncc", "csrt"):
            unread += ["template_weights_dir"]
        bad = [k for k in unread if getattr(self, k) != type(self).model_fields[k].default]
        if bad:
            raise ValueError(f"template_backend = {self.template_backend!r} ignores "
                             + ", ".join(f"tracker.{k}" for k in bad) + " (remove them, or pick the backend that reads them)")
        return self

    @model_validator(mode="after")
    def _nanotrack_needs_weights(self) -> "TrackerConfig":
        if self.template_backend == "nanotrack" and not self.template_weights_dir.strip():
            raise ValueError("template_backend = \"nanotrack\" needs template_weights_dir (the folder of its two ONNX files)")
        return self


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

    @model_validator(mode="after")
    def _ground_range_needs_a_height(self) -> "StandoffConfig":
        if self.ground_range and not self.assumed_target_height_m > 0.0:
            raise ValueError("ground_range needs assumed_target_height_m > 0 (the stand-off in metres)")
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


# --------------------------------------------------------------------------- safety / flight
class SafetyConfig(_Section):
    """The app's own watchdog and what it does when things go wrong."""

    command_max_age_s: Pos = 0.1  # a command older than this is never sent: hand back to PX4
    offboard_request: Literal["auto", "pilot"] = "auto"  # "pilot": wait for the pilot to switch
    pre_offboard_stream_s: Pos = 1.5  # stream setpoints this long before asking for OFFBOARD
    level_out_s: NonNeg = 1.0  # the loss sequence's "hold": level at hover thrust this long
    # After the tracker's coast_timeout_s (LOST), in order: "hold" (level at hover thrust for
    # level_out_s, optional, first), then one way out of OFFBOARD: "handback" (offboard stop ->
    # PX4 HOLD), "land" (PX4 LAND) or "rtl" (PX4 RTL).  A refused LAND / RTL falls back to HOLD.
    target_lost_sequence: list[Literal["hold", "handback", "land", "rtl"]] = ["hold", "handback"]
    arm: bool = False  # arm the vehicle before OFFBOARD (the simulator does; a real drone: pilot)
    exit_when_done: bool = False  # after hand-back, exit instead of waiting for a new prompt

    @model_validator(mode="after")
    def _loss_sequence_ends_out_of_offboard(self) -> "SafetyConfig":
        seq = self.target_lost_sequence
        exits = [x for x in seq if x != "hold"]
        if len(exits) != 1 or seq[-1] == "hold" or seq.count("hold") > 1 or (seq.count("hold") and seq[0] != "hold"):
            raise ValueError('target_lost_sequence: an optional "hold" first, then exactly one of "handback", '
                             f'"land", "rtl" (never an endless hover in OFFBOARD), not {seq}')
        return self


class PromptConfig(_Section):
    """How an operator picks the target: the live view / JSON API, and --prompt."""

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 8765  # 0 = any free port
    token: str = ""  # required in X-Companion-Token when not bound to loopback
    liveview_enabled: bool = True
    liveview_max_fps: Annotated[float, Field(gt=0.0, le=60.0)] = 10.0
    liveview_jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 70
    max_body_bytes: Annotated[int, Field(gt=0, le=1 << 20)] = 4096
    max_requests_per_s: Annotated[float, Field(gt=0.0)] = 20.0

    @model_validator(mode="after")
    def _token_off_loopback(self) -> "PromptConfig":
        if self.host not in ("127.0.0.1", "localhost", "::1") and not self.token:
            raise ValueError("a token is required when the prompt server is bound off loopback")
        return self


class RecordConfig(_Section):
    """Flight recording for replay."""

    enabled: bool = False
    dir: str = "recordings"
    frame_every: Annotated[int, Field(ge=1)] = 1  # keep every n-th processed frame
    jpeg_quality: Annotated[int, Field(ge=10, le=100)] = 90
    rotate_mb: Annotated[float, Field(gt=0.0)] = 256.0
    image_format: Literal["jpg", "raw", "png"] = "jpg"  # raw (bgr8) / png: lossless, a replay sees the exact pixels
    # Chunk closed, written and fsync'ed this often: a kill or a power cut loses at most this.
    fsync_interval_s: Annotated[float, Field(gt=0.0, le=10.0)] = 0.5
    max_pending_frames: Annotated[int, Field(ge=1, le=10000)] = 30  # more queued images: drop (counted)


class SimConfig(_Section):
    """Simulator noise, rates and latency (used by `companion sim` and the mock PX4 peer)."""

    gyro_noise_radps: NonNeg = 0.003
    accel_noise_mps2: NonNeg = 0.05
    attitude_noise_rad: NonNeg = 0.002
    physics_dt_s: Annotated[float, Field(gt=0.0, le=0.02)] = 0.005
    camera_rate_hz: Annotated[float, Field(gt=0.0, le=240.0)] = 30.0  # real-time renderer rate (may be < camera.rate_hz)
    # Lockstep: detections reach the tracker this long after the frame (None: one camera period).
    perception_latency_s: NonNeg | None = None
    # Lockstep --latency measured: the drone's computer is this many times faster than this host.
    compute_speedup: Pos = 1.0
    camera_mount_pitch_deg: Annotated[float, Field(ge=-90.0, le=90.0)] = 0.0
    offboard_loss_timeout_s: NonNeg = 1.0  # PX4 COM_OF_LOSS_T
    offboard_loss_action: Literal["position", "altitude", "hold", "land"] = "hold"
    # The simulated airframe's hover thrust, which its emulated PX4 reports as MPC_THR_HOVER (PX4's range)
    hover_thrust_01: Annotated[float, Field(ge=0.1, le=0.8)] = 0.5


class Profile(_Section):
    name: str = "unnamed"
    description: str = ""
    link: LinkConfig = LinkConfig()
    camera: CameraConfig = CameraConfig()
    perception: PerceptionConfig = PerceptionConfig()
    tracker: TrackerConfig = TrackerConfig()
    controller: ControllerConfig = ControllerConfig()
    safety: SafetyConfig = SafetyConfig()
    prompt: PromptConfig = PromptConfig()
    record: RecordConfig = RecordConfig()
    sim: SimConfig = SimConfig()
    # Where the profile was loaded from (not a TOML key: set by the loader).
    source_path: str | None = Field(default=None, exclude=True)

    def with_overrides(self, overrides: dict[str, Any]) -> "Profile":
        """A copy with dotted-path overrides applied and re-validated: {"link.connect_url": ...}."""
        data = self.model_dump(mode="python")
        for dotted, value in overrides.items():
            node = data
            parts = dotted.split(".")
            for p in parts[:-1]:
                node = node.setdefault(p, {})
            node[parts[-1]] = value
        try:
            prof = Profile.model_validate(data)
        except ValidationError as e:
            raise ProfileError(self.source_path or "<overrides>", _flatten(e)) from None
        return prof.model_copy(update={"source_path": self.source_path})


# --------------------------------------------------------------------------- loading
class ProfileError(Exception):
    """A profile that cannot be used.  ``errors`` is a list of (dotted.path, reason)."""

    def __init__(self, file: str | os.PathLike, errors: list[tuple[str, str]]):
        self.file = str(file)
        self.errors = errors
        super().__init__("\n".join(self.lines()))

    def lines(self) -> list[str]:
        # An error about the file as a whole (path "") reads "FILE: reason".
        return [f"{self.file}: {p}: {r}" if p else f"{self.file}: {r}" for p, r in self.errors]


def shipped_profiles_dir() -> Path:
    env = os.environ.get("COMPANION_PROFILES_DIR")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "profiles"


def resolve_profile_path(name_or_path: str | os.PathLike, relative_to: Path | None = None) -> Path:
    s = str(name_or_path)
    p = Path(s)
    if p.suffix == ".toml" or os.sep in s or "/" in s:
        if not p.is_absolute() and relative_to is not None:
            p = relative_to / p
        return p
    return shipped_profiles_dir() / f"{s}.toml"


def _flatten(e: ValidationError) -> list[tuple[str, str]]:
    out = []
    for err in e.errors():
        path = ".".join(str(x) for x in err["loc"]) or "<root>"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        out.append((path, msg))
    return out


def _merge(base: dict, child: dict) -> dict:
    out = dict(base)
    for k, v in child.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = _merge(out[k], v)
        else:
            out[k] = v
    return out


def _says_something(path: Path, data: dict) -> None:
    """Refuse a file that names nothing: a 0-byte file (a failed write, a full disk) or stray tables
    would otherwise validate and fly on defaults (hover thrust, a guessed camera)."""
    if not data:
        raise ProfileError(path, [("", "empty profile: it must set name or extends (a failed write leaves such a file)")])
    if "name" not in data and "extends" not in data:
        raise ProfileError(path, [("", "neither name nor extends: say which profile this is (name = ...) or what it builds on (extends = \"indoor\")")])
    if "name" in data and not (isinstance(data["name"], str) and data["name"].strip()):
        raise ProfileError(path, [("name", "must be a non-empty string")])


def _load_raw(path: Path, chain: tuple[Path, ...]) -> dict:
    rp = path.resolve()
    if rp in chain:
        cycle = " -> ".join(str(c) for c in (*chain, rp))
        raise ProfileError(chain[0], [("extends", f"extends cycle: {cycle}")])
    if not path.is_file():
        where = chain[-1] if chain else path
        field = "extends" if chain else "<file>"
        raise ProfileError(where, [(field, f"profile file not found: {path}")])
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise ProfileError(path, [("<toml>", f"TOML syntax error: {e}")]) from None
    except UnicodeDecodeError as e:
        raise ProfileError(path, [("<file>", f"not UTF-8 text: {e}")]) from None
    _says_something(path, data)
    parent = data.pop("extends", None)
    if parent is None:
        return data
    if not isinstance(parent, str) or not parent:
        raise ProfileError(path, [("extends", "must be a profile name or a path string")])
    base = _load_raw(resolve_profile_path(parent, path.parent), (*chain, rp))
    return _merge(base, data)


def load_profile(name_or_path: str | os.PathLike) -> Profile:
    """Load, merge ``extends`` chains and validate a profile.  Raises :class:`ProfileError`."""
    path = resolve_profile_path(name_or_path)
    data = _load_raw(path, ())
    try:
        prof = Profile.model_validate(data)
    except ValidationError as e:
        raise ProfileError(path, _flatten(e)) from None
    return prof.model_copy(update={"source_path": str(path)})


def profile_to_toml(profile: Profile) -> str:
    """The resolved profile as TOML text (for `companion profile show`)."""
    data = profile.model_dump(mode="json")

    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, list):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)

    lines: list[str] = []

    def emit(prefix: str, d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict) and v is not None}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars.items():
            lines.append(f"{k} = {fmt(v)}")
        for k, v in tables.items():
            emit(f"{prefix}.{k}" if prefix else k, v)

    emit("", data)
    return "\n".join(lines).lstrip() + "\n"
