"""The profile's inputs: the autopilot link, the camera, perception."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config._base import NonNeg, Pos, Unit, _Section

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
