"""The one error type of the perception layer: bad weights, bad configuration, bad input.

Raised at construction (start-up) for a missing / corrupt / wrong-shape weights file, so a flight
never starts with a detector that would fail on its first frame.
"""


class PerceptionError(Exception):
    """A perception backend cannot be built or cannot process its input (message says why)."""
