"""Typed messages passed between the stages of the pipeline.

Every message is a small frozen dataclass.  Times are seconds on the app's clock
(:mod:`companion.clock`: ``time.monotonic()`` in production, shared by every process on one
machine; simulated seconds in the lockstep simulator), named ``t_s``.
Frames and units are in the field names:

* ``_px``     image pixels, origin at the top-left corner, u to the right, v down;
* ``_xywh_px`` a box as (x_left, y_top, width, height) in pixels of the full camera frame;
* ``_frd``    body frame Forward-Right-Down (PX4);  ``_ned`` world North-East-Down (PX4);
* quaternions are ``[w, x, y, z]`` and rotate vectors of the first frame named into the second
  (``q_frd_to_ned`` maps a body FRD vector to NED), as in MAVLink's SET_ATTITUDE_TARGET.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a)
    if a.flags.writeable:
        a = a.copy()
        a.flags.writeable = False
    return a


@dataclass(frozen=True, slots=True)
class Frame:
    """One camera image.  ``image_bgr`` is HxWx3 uint8 (OpenCV order)."""

    t_s: float
    seq: int
    image_bgr: np.ndarray
    # Ground truth from a simulator or an annotated dataset; never used by the product path
    # except by the explicitly named `oracle` perception.
    truth_box_xywh_px: tuple[float, float, float, float] | None = None

    @property
    def size_wh_px(self) -> tuple[int, int]:
        h, w = self.image_bgr.shape[:2]
        return int(w), int(h)


@dataclass(frozen=True, slots=True)
class PointPrompt:
    """Start on the object under a point (the paper's click), in pixels of the full camera frame."""

    x_px: float
    y_px: float


@dataclass(frozen=True, slots=True)
class BoxPrompt:
    """Start on a given box, in pixels of the full camera frame (a tuple from the operator's
    inbox; any four numbers, e.g. a dataset's float array, are taken as given)."""

    box_xywh_px: tuple[float, float, float, float]


# What ``TargetTracker.start`` is told to follow (the operator's inbox also carries ``Release``,
# companion/io/prompt.py, which is not a start).
TrackerPrompt = PointPrompt | BoxPrompt


@dataclass(frozen=True, slots=True)
class ImuSample:
    """Newest attitude + body rates (+ specific force when the link has it)."""

    t_s: float
    gyro_frd_radps: np.ndarray  # (3,) body rates p, q, r
    q_frd_to_ned: np.ndarray  # (4,) w, x, y, z
    accel_frd_mps2: np.ndarray | None = None  # (3,) specific force, about (0, 0, -9.81) at rest
    # PX4's local position (origin: where its estimator started) and a downward distance sensor
    # (None: not reported, stale, or out of its valid range): the altitude guard's inputs
    z_ned_m: float | None = None
    vz_ned_mps: float | None = None
    distance_bottom_m: float | None = None
    # PX4's horizontal velocity (north, east; None: not reported or stale): the motion range's travel
    vx_ned_mps: float | None = None
    vy_ned_mps: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "gyro_frd_radps", _readonly(np.asarray(self.gyro_frd_radps, dtype=float)))
        object.__setattr__(self, "q_frd_to_ned", _readonly(np.asarray(self.q_frd_to_ned, dtype=float)))
        if self.accel_frd_mps2 is not None:
            object.__setattr__(self, "accel_frd_mps2", _readonly(np.asarray(self.accel_frd_mps2, dtype=float)))

    def is_finite(self) -> bool:
        ok = bool(np.all(np.isfinite(self.gyro_frd_radps)) and np.all(np.isfinite(self.q_frd_to_ned)))
        if ok and self.accel_frd_mps2 is not None:
            ok = bool(np.all(np.isfinite(self.accel_frd_mps2)))
        return ok and np.isfinite(self.t_s)


@dataclass(frozen=True, slots=True)
class Detections:
    """Class-agnostic detections of one frame.

    ``boxes_xywh_px`` (N, 4) float32 in pixels of the full camera frame; ``scores`` (N,);
    ``features`` (N, D) float32, L2-normalised appearance vectors (one per box, the detector's
    multi-scale maps sampled at the box centre) or None; ``target_feature`` (D,) the feature
    re-extracted from the target-masked copy of the frame (the paper's masked re-feed) at
    ``mask_box_xywh_px``, or None when no mask was asked for.
    """

    t_s: float
    frame_seq: int
    image_size_wh_px: tuple[int, int]
    boxes_xywh_px: np.ndarray
    scores: np.ndarray
    features: np.ndarray | None = None
    target_feature: np.ndarray | None = None
    mask_box_xywh_px: np.ndarray | None = None
    masks: np.ndarray | None = None  # (N, h, w) bool at some reduced resolution, optional
    latency_s: float = 0.0  # time spent in the detector for this frame

    def __len__(self) -> int:
        return int(self.boxes_xywh_px.shape[0])

    @staticmethod
    def empty(t_s: float, frame_seq: int, image_size_wh_px: tuple[int, int]) -> "Detections":
        return Detections(
            t_s=t_s,
            frame_seq=frame_seq,
            image_size_wh_px=image_size_wh_px,
            boxes_xywh_px=np.zeros((0, 4), np.float32),
            scores=np.zeros((0,), np.float32),
        )


class TrackState(str, enum.Enum):
    """What the tracker knows about the target."""

    IDLE = "idle"  # no target selected
    TRACKING = "tracking"  # a box was associated with the last frame
    COASTING = "coasting"  # no acceptable box recently: EKF prediction only
    LOST = "lost"  # coasting longer than the profile allows


@dataclass(frozen=True, slots=True)
class TargetEstimate:
    """The tracker's belief about the target at ``t_s`` (EKF state, predicted at IMU rate)."""

    t_s: float
    state: TrackState
    box_xywh_px: np.ndarray  # (4,) EKF box (predicted or updated)
    velocity_pxps: np.ndarray  # (2,) image velocity of the box's top-left / centre
    score: float = 0.0  # combined score of the last associated box
    measured_box_xywh_px: np.ndarray | None = None  # the detection chosen in the last frame
    frame_seq: int = -1  # the frame of the last association
    since_update_s: float = 0.0  # time since the last association
    # hints for the detector on the next frame, carried here rather than asked of the tracker: the
    # box to mask in its re-feed (None: no target), and whether its proposals should search the
    # whole frame (re-detection: the target is not where it is believed)
    mask_box_xywh_px: np.ndarray | None = None
    full_search: bool = False
    # the tracker's count of its calls when the call that returned this took effect: the order in
    # which calls from several threads changed its state, which their returns need not keep (a
    # recording sorts by it); -1: not counted
    call_seq: int = -1

    @property
    def centre_px(self) -> np.ndarray:
        b = self.box_xywh_px
        return np.array([b[0] + 0.5 * b[2], b[1] + 0.5 * b[3]])


@dataclass(frozen=True, slots=True)
class AttitudeThrust:
    """An offboard setpoint for PX4: attitude FRD->NED and normalised collective thrust."""

    t_s: float  # when it was computed
    q_frd_to_ned: np.ndarray  # (4,) w, x, y, z, unit
    thrust_01: float  # 0..1, PX4's normalised thrust (hover at the hover thrust)
    source: str = ""  # who made it: "visual", "hover", "level-out", ...
    info: dict = field(default_factory=dict, compare=False)  # diagnostics for logs/plots

    def __post_init__(self) -> None:
        object.__setattr__(self, "q_frd_to_ned", _readonly(np.asarray(self.q_frd_to_ned, dtype=float)))


@dataclass(frozen=True, slots=True)
class LinkStatus:
    """What the autopilot link says at one instant (the flight core's view of PX4)."""

    connected: bool  # heartbeats arrive
    telemetry_problem: str | None  # None when attitude and rates are fresh, else why not
    flight_mode: str  # PX4's mode as reported ("OFFBOARD", "HOLD", "POSCTL", ..., "UNKNOWN")
    mode_changed_t_s: float  # when the reported mode last changed (-inf: never seen)
    armed: bool
