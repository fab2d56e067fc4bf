"""The flight sections (safety, prompt, recording, simulator) and the whole :class:`Profile`."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator

from companion.config._base import NonNeg, Pos, ProfileError, _Section, _flatten
from companion.config.controller import ControllerConfig
from companion.config.sensing import CameraConfig, LinkConfig, PerceptionConfig
from companion.config.tracker import TrackerConfig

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
