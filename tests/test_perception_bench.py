"""`companion bench` produces its JSON (structure only: speed is measured, never asserted)."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_embedded_json(tmp_path):
    out = tmp_path / "bench.json"
    r = subprocess.run([sys.executable, "-m", "companion", "bench", "--backends", "embedded", "--seconds", "0.05",
                        "--threads", "1", "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-2000:]
    rep = json.loads(out.read_text())
    m = rep["machine"]
    assert m["cores"] >= 1 and m["torch"] and "cpu" in m
    (res,) = rep["results"]
    assert res["backend"] == "embedded" and res["feature_dim"] == 496
    for key in ("batch1_no_mask", "batch2_masked_refeed", "features_at_300_boxes"):
        assert res[key]["runs"] >= 3 and res[key]["median_ms"] > 0
    assert res["peak_rss_mb"] > 0 and res["detections_batch2"] > 0
    # what the product applied to the process, and the tracking path (detector + tracker) by stage
    assert res["runtime"]["torch_threads"] == 1 and res["runtime"]["torch_interop_threads"] == 1
    tl = res["tracking_loop"]
    assert tl["frames"] >= 3 and tl["median_ms"] > 0 and tl["fps_median"] > 0
    stages = tl["stages_median_ms"]["all_frames"]
    for key in ("proposals_ms", "backbone_live_ms", "sampling_ms", "tracker_prepare_ms", "tracker_update_ms", "process_ms"):
        assert stages[key] > 0, key


def test_configure_runtime_applies_and_reports():
    from companion.runtime import applied, configure_runtime

    import cv2
    import torch

    got = configure_runtime(1)
    assert got == applied()
    assert got["torch_threads"] == torch.get_num_threads() == 1
    assert got["opencv_threads"] == cv2.getNumThreads()
    assert got["torch_interop_threads"] == torch.get_num_interop_threads()
    assert "allocator" in got
    if got["allocator"].startswith("glibc") and isinstance(got.get("mallopt"), dict):
        assert got["mallopt"]["M_MMAP_MAX"] == 0
