"""The app: one flight core, two drivers.

* :mod:`~companion.app.core`      the state machine and the per-tick decisions (pure, synchronous);
* :mod:`~companion.app.signals`   its vocabulary: tick inputs, events in, actions out;
* :mod:`~companion.app.flight`    the parts and one tick (predict -> core -> actions), driver-neutral;
* :mod:`~companion.app.perception_worker`  newest frame -> detections -> tracker;
* :mod:`~companion.app.watchdog`  the freshness of what was last sent;
* :mod:`~companion.app.ticker`    the real-time tick clock;
* :mod:`~companion.app.supervisor` :class:`App`, the real-time driver (asyncio + MAVSDK: ``companion run``);
* :mod:`~companion.app.state`     states, counters, the snapshot the live view reads.

The lockstep driver is the simulator's (:mod:`companion.sim.drivers.lockstep`).
"""

from companion.app.flight import FlightApp
from companion.app.state import COMMANDING, ENGAGED, AppSnapshot, Counters, FlightState
from companion.app.supervisor import App

__all__ = ["App", "FlightApp", "FlightState", "AppSnapshot", "Counters", "COMMANDING", "ENGAGED"]
