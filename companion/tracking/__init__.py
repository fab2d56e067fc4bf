"""companion.tracking: the paper's multi-layered single-target tracker.

``Tracker`` (tracker.py) implements :class:`companion.protocols.TargetTracker` (``start`` /
``predict`` / ``update`` / ``release``): point / box initialisation, the combined IOU + EKF + appearance score (scoring.py), the box EKF with gyro
compensation (ekf.py), the appearance memory (memory.py), and the TRACKING / COASTING / LOST states.
"""

from companion.tracking.tracker import Tracker

__all__ = ["Tracker"]
