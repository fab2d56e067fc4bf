"""The learned layer's backbone on ONNX Runtime (the default when installed) gives the torch
reference's features within float tolerance."""

from __future__ import annotations

import numpy as np

from companion.tracking.learned import _Backbone


def test_learned_backbone_onnxruntime_matches_torch():
    bb = _Backbone()
    assert bb._ort is not None  # the [onnx] extra is part of the install
    rng = np.random.default_rng(0)
    windows = rng.integers(0, 256, (2, 192, 192, 3), dtype=np.uint8)
    fast = bb.features(windows)
    ort, bb._ort = bb._ort, None
    try:
        ref = bb.features(windows)
    finally:
        bb._ort = ort
    assert fast.shape == ref.shape == (2, 152, 24, 24) and fast.dtype == np.float32
    assert np.abs(fast - ref).max() <= 1e-5 * np.abs(ref).max()
