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
