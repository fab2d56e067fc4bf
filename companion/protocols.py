"""The seams between the stages: small protocols that the app depends on, and nothing else.

Implementations live in ``perception/``, ``tracking/``, ``control/``, ``io/`` and ``operator/``.
All of them are synchronous and pure except the camera and the autopilot link; the asyncio app
only moves messages between them (perception runs in a worker thread).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from companion.messages import AttitudeThrust, Detections, Frame, ImuSample, TargetEstimate, TrackerPrompt


@runtime_checkable
class Perception(Protocol):
    """Frame -> class-agnostic detections with appearance features.

    ``mask_box_xywh_px``: the box whose target-masked copy of the frame is batched with the frame
    (the paper's masked re-feed); its feature comes back as ``Detections.target_feature``.
    ``full_search``: the tracker's hint (``TargetEstimate.full_search``) that this frame's
    proposals search the whole frame, not only around the mask box (re-detection).
    Called from a worker thread, one frame at a time.
    """

    name: str

    def process(self, frame: Frame, mask_box_xywh_px: np.ndarray | None = None,
                full_search: bool = False) -> Detections: ...


@runtime_checkable
class TargetTracker(Protocol):
    """The multi-layered single-target tracker (method.md section 2).

    One face, pytracking-style, the image always explicit: ``start`` on a frame, ``predict`` at IMU
    rate, ``update`` on each later frame, ``release``.  ``image_bgr`` is the frame's HxWx3 uint8 image
    (``Frame.image_bgr``; None where the caller has no pixels, e.g. a recording without images: the
    pixel layers then sit the frame out); ``detections`` are the same frame's (their ``t_s`` /
    ``frame_seq`` are the frame's time and number).  The image, not the Frame, so that no ground
    truth (``Frame.truth_box_xywh_px``) can reach the tracker.  Each call returns the estimate it
    left, whose ``call_seq`` (when the tracker counts its calls) orders the calls as they took
    effect: what a recording of the calls made from several threads is replayed in.
    """

    def start(self, image_bgr: np.ndarray | None, detections: Detections | None,
              prompt: TrackerPrompt) -> TargetEstimate:
        """Start on a new target: ``PointPrompt`` -- the object under the point (IDLE if the point
        is outside or nothing is found there; needs the detections); ``BoxPrompt`` -- the given box
        (IDLE if it is not a finite box with area), its appearance from the overlapping detection."""
        ...

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        """EKF prediction to ``t_s`` (at IMU rate), gyro-compensated when rates are given."""
        ...

    def update(self, image_bgr: np.ndarray | None, detections: Detections) -> TargetEstimate:
        """Associate this frame's detections (EKF update when a box is accepted).  Every estimate
        carries the detector's hints for the next frame (``mask_box_xywh_px``, ``full_search``)."""
        ...

    def release(self) -> TargetEstimate:
        """Forget the target; -> the (idle) estimate it leaves."""
        ...


@runtime_checkable
class CommandSource(Protocol):
    """Target estimate + newest IMU sample -> an attitude/thrust setpoint (not yet sanitised)."""

    def step(self, estimate: TargetEstimate | None, imu: ImuSample, t_s: float) -> AttitudeThrust: ...

    def reset(self) -> None: ...

    # Optional: the hover thrust to fly (PX4's MPC_THR_HOVER or the profile's pin), given by the
    # flight core once the link is up; a source that uses one and lacks this method must be built
    # with a pinned controller.hover_thrust_01.
    # def set_hover_thrust(self, value_01: float) -> None: ...


class AppObserver(Protocol):
    """Gets every message the app handles (recorder, live view).  Must never block: queue and return."""

    def on_frame(self, frame: Frame) -> None: ...

    def on_detections(self, frame: Frame, detections: Detections) -> None: ...

    def on_estimate(self, estimate: TargetEstimate) -> None: ...

    def on_imu(self, imu: ImuSample) -> None: ...

    def on_command(self, command: AttitudeThrust, sent_t_s: float) -> None: ...

    def on_state(self, old: str, new: str, reason: str, t_s: float) -> None: ...


@runtime_checkable
class CameraSource(Protocol):
    """A camera that keeps only its newest frame (no backlog).  Capture runs in its own thread.

    ``latest()`` never blocks; it returns the newest frame not yet returned, else None.
    ``ended`` turns True when the source is exhausted or lost (an image folder's end is a loss).
    ``dropped`` counts frames overwritten before anyone took them.
    """

    ended: bool
    dropped: int

    def start(self) -> None: ...

    def latest(self) -> Frame | None: ...

    def close(self) -> None: ...
