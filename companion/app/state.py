"""The app's flight states, counters and the read-only snapshot the live view reads.

State machine (system.md, implemented in :mod:`companion.app.core`)::

    CONNECTING -> WAITING_FOR_TARGET -> ARMED_STREAMING -> OFFBOARD_TRACKING <-> COASTING
                                                        \\-> LOST (level-out) -> HANDING_BACK
                                                            LOST -- re-acquired in the level-out --> OFFBOARD_TRACKING
    any commanding state -- watchdog / link / telemetry / release / SIGTERM --> HANDING_BACK
    HANDING_BACK (offboard stop -> PX4 HOLD) -> WAITING_FOR_TARGET | DONE
    pilot leaves OFFBOARD -> WAITING_FOR_TARGET (yield: no mode request, never re-engages by itself)

ARMED_STREAMING streams hover setpoints for ``safety.pre_offboard_stream_s`` before OFFBOARD is
requested (PX4 refuses OFFBOARD without a > 2 Hz stream for > 1 s).
"""

from __future__ import annotations

import enum
from dataclasses import asdict, dataclass, field

from companion.messages import AttitudeThrust, Detections, Frame, TargetEstimate, TrackState


class FlightState(str, enum.Enum):
    CONNECTING = "CONNECTING"
    WAITING_FOR_TARGET = "WAITING_FOR_TARGET"
    ARMED_STREAMING = "ARMED_STREAMING"
    OFFBOARD_TRACKING = "OFFBOARD_TRACKING"
    COASTING = "COASTING"
    LOST = "LOST"
    HANDING_BACK = "HANDING_BACK"
    DONE = "DONE"


# States in which the app sends setpoints.
COMMANDING = frozenset({FlightState.ARMED_STREAMING, FlightState.OFFBOARD_TRACKING, FlightState.COASTING,
                        FlightState.LOST})
# States in which PX4 flies our setpoints (OFFBOARD granted).
ENGAGED = frozenset({FlightState.OFFBOARD_TRACKING, FlightState.COASTING, FlightState.LOST})


@dataclass
class Counters:
    ticks: int = 0
    setpoints_sent: int = 0
    overruns: int = 0  # ticks that started more than one period late
    max_late_ms: float = 0.0
    offboard_requests: int = 0
    offboard_refused: int = 0
    handbacks: int = 0
    handback_failures: int = 0
    watchdog_trips: int = 0
    link_losses: int = 0
    telemetry_stale: int = 0
    pilot_takeovers: int = 0
    rejected_commands: int = 0  # non-finite / too old / source raised
    frames: int = 0
    frames_dropped: int = 0
    perception_errors: int = 0
    tracker_errors: int = 0
    predict_skipped: int = 0  # tracker busy in update: the last estimate reused
    prompts: int = 0
    arm_failures: int = 0
    reacquired_in_level_out: int = 0  # LOST -> OFFBOARD_TRACKING: the tracker found the target during the level-out

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class AppSnapshot:
    """What the app is doing now (copied references: read-only messages, safe across threads)."""

    t_s: float
    flight_state: str
    track_state: str
    offboard_active: bool
    armed: bool
    link_ok: bool
    flight_mode: str
    frame: Frame | None = None
    detections: Detections | None = None
    estimate: TargetEstimate | None = None
    command: AttitudeThrust | None = None
    counters: dict = field(default_factory=dict)
    last_reason: str = ""


def effective_track_state(estimate: TargetEstimate | None, selected: bool) -> TrackState:
    """The tracker's state, or (no tracker) TRACKING while a prompt selected a target."""
    if estimate is not None:
        return estimate.state
    return TrackState.TRACKING if selected else TrackState.IDLE
