"""companion.control: the paper's model-free visual controller, made safe to fly.

* :mod:`law` — the control law as pure functions with the paper's symbols (ENU/FLU inside,
  PX4's FRD->NED attitude and normalised thrust out);
* :mod:`standoff` — beyond the paper: a stand-off approach from the target's apparent size and
  its growth rate (time to contact);
* :mod:`visual_controller` — :class:`VisualController`, the CommandSource the app runs at IMU rate
  (limits, coasting / lost behaviour, no derivative spikes, never a non-finite command);
* :mod:`limits` — :func:`sanitize`, the app's last check on every setpoint.
"""

from companion.control.visual_controller import VisualController

__all__ = ["VisualController"]
