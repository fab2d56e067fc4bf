"""What goes into the flight core and what comes out (:mod:`companion.app.core`): plain frozen values.

* actions (the core -> its driver, carried out in order): :class:`Transition`, :class:`Send`,
  :class:`EnableCommanding`, :class:`DisableCommanding`, :class:`StartOffboard`, :class:`CancelStart`,
  :class:`Arm`, :class:`StopOffboard`, :class:`ReleaseTarget`, :class:`SelectTarget`, :class:`Finish`;
* events (the driver -> the core: answers to requests, what other threads saw): :class:`LinkReady`,
  :class:`LinkFailed`, :class:`OffboardResult`, :class:`ArmResult`, :class:`HoldResult`,
  :class:`WatchdogTrip`, :class:`CommandRejected`, :class:`Fault`;
* :class:`TickInputs` (one tick's view of the world) and :class:`Step` (a call's result).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from companion.app.state import FlightState
from companion.messages import AttitudeThrust, ImuSample, LinkStatus, TargetEstimate


# ---------------------------------------------------------------------------------------- actions
@dataclass(frozen=True)
class Transition:
    old: FlightState
    new: FlightState
    reason: str


@dataclass(frozen=True)
class Send:
    """Send this (sanitised) setpoint, unless it is older than ``safety.command_max_age_s`` by the
    driver's clock (then report :class:`CommandRejected`)."""

    command: AttitudeThrust


@dataclass(frozen=True)
class EnableCommanding:
    """Allow sends; the freshness clock of the watchdog starts now."""


@dataclass(frozen=True)
class DisableCommanding:
    pass


@dataclass(frozen=True)
class StartOffboard:
    """Ask PX4 for OFFBOARD; answer with :class:`OffboardResult`."""


@dataclass(frozen=True)
class CancelStart:
    """Forget a pending OFFBOARD request (its answer, if one still comes, is handled)."""


@dataclass(frozen=True)
class Arm:
    """Ask PX4 to arm; answer with :class:`ArmResult`."""


@dataclass(frozen=True)
class StopOffboard:
    """Leave OFFBOARD: offboard stop -> PX4 HOLD (``then = "HOLD"``), or ask PX4 for LAND / RTL;
    answer with :class:`HoldResult` of the same ``purpose``."""

    purpose: str  # "handback" | "cleanup" (OFFBOARD granted after we gave up) | "shutdown"
    timeout_s: float | None = None
    then: str = "HOLD"  # "HOLD" | "LAND" | "RTL"


@dataclass(frozen=True)
class ReleaseTarget:
    """Drop the target: the tracker's release, no pending point prompt, no selection."""


@dataclass(frozen=True)
class SelectTarget:
    """Select the target as the operator asked (a point or a box prompt)."""

    prompt: Any


@dataclass(frozen=True)
class Finish:
    """The flight is over (``safety.exit_when_done``): the driver stops."""

    reason: str


Action = Transition | Send | EnableCommanding | DisableCommanding | StartOffboard | CancelStart | Arm | \
    StopOffboard | ReleaseTarget | SelectTarget | Finish


# ---------------------------------------------------------------------------------------- events
@dataclass(frozen=True)
class LinkReady:
    reason: str = "autopilot connected"
    # What flies as the hover thrust (resolve_hover_thrust: PX4's MPC_THR_HOVER or the profile's
    # pin); None: the profile's controller.hover_thrust_01, and without one the flight ends here.
    hover_thrust_01: float | None = None


@dataclass(frozen=True)
class LinkFailed:
    reason: str


@dataclass(frozen=True)
class OffboardResult:
    ok: bool
    reason: str
    t_s: float  # when the answer arrived


@dataclass(frozen=True)
class ArmResult:
    ok: bool
    reason: str


@dataclass(frozen=True)
class HoldResult:
    ok: bool
    reason: str
    purpose: str = "handback"


@dataclass(frozen=True)
class WatchdogTrip:
    """The watchdog found the last SENT setpoint too old; it already stopped sending and (in
    OFFBOARD) asked PX4 for HOLD itself."""

    reason: str


@dataclass(frozen=True)
class CommandRejected:
    reason: str


@dataclass(frozen=True)
class Fault:
    """A bug in a driver's tick: hand back."""

    reason: str


Event = LinkReady | LinkFailed | OffboardResult | ArmResult | HoldResult | WatchdogTrip | CommandRejected | Fault


# ---------------------------------------------------------------------------------------- inputs
@dataclass(frozen=True)
class TickInputs:
    imu: ImuSample | None
    link: LinkStatus
    estimate: TargetEstimate | None = None  # the tracker's prediction for ``now`` (None: none)
    selected: bool = False  # a target is selected (with no tracker: a prompt came)
    frame_age_s: float | None = None  # since the newest camera frame; None = no camera + tracker
    prompts: tuple = ()
    events: tuple = ()


@dataclass
class Step:
    state: FlightState
    actions: list = field(default_factory=list)

    @property
    def transitions(self) -> list[Transition]:
        return [a for a in self.actions if isinstance(a, Transition)]
