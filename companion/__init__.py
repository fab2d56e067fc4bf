"""companion: a PX4 offboard companion app that follows any object a person points at."""

__version__ = "0.1.0"
