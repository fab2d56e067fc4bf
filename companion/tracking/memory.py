"""The appearance memory (method.md section 2): a complementary filter on feature vectors.

``F_memory^t = α F_memory^{t-1} + (1 - α) F_target^t``, re-normalised to unit length so that the
cosine term stays comparable over time.  ``F_target`` is the masked re-feed feature
(``Detections.target_feature``) when it belongs to the chosen box, else the chosen box's own
feature.  Non-finite or zero vectors are ignored (the memory keeps its last value).
"""

from __future__ import annotations

import numpy as np


def _unit(v) -> np.ndarray | None:
    if v is None:
        return None
    a = np.asarray(v, dtype=np.float32).reshape(-1)
    if a.size == 0 or not np.all(np.isfinite(a)):
        return None
    n = float(np.linalg.norm(a))
    if n < 1e-12:
        return None
    return a / n


class AppearanceMemory:
    def __init__(self, alpha: float):
        self.alpha = float(alpha)
        self.vector: np.ndarray | None = None

    def reset(self, feature=None) -> None:
        self.vector = _unit(feature)

    def update(self, feature) -> bool:
        """Blend a new target feature in; True when it was used."""
        f = _unit(feature)
        if f is None:
            return False
        if self.vector is None or self.vector.shape != f.shape:
            self.vector = f
            return True
        m = self.alpha * self.vector + (1.0 - self.alpha) * f
        u = _unit(m)
        if u is not None:
            self.vector = u
        return True
