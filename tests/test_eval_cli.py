"""End to end: `companion eval` on the real sequences reproduces the README's CSRT baselines."""

import json
from pathlib import Path

import pytest

from companion.cli import main

SOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sot"


def _baselines(tracker):
    rows = [json.loads(line) for line in (SOT / "baselines.jsonl").read_text().splitlines() if line.strip()]
    return {r["sequence"]: r for r in rows if r["tracker"] == tracker}


@pytest.mark.skipif(not (SOT / "baselines.jsonl").is_file(), reason="shared/data/sot not present")
def test_csrt_matches_readme_baselines(tmp_path):
    import cv2

    if not hasattr(cv2, "TrackerCSRT_create"):
        pytest.skip("CSRT needs opencv-contrib")
    cv2.setNumThreads(1)
    rc = main(["eval", "--dataset", str(SOT), "--trackers", "csrt", "--out", str(tmp_path), "--no-progress"])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    base = _baselines("csrt")
    assert set(m["sequences"]) == set(base)
    for seq, row in base.items():
        got = m["sequences"][seq]["csrt"]
        assert abs(got["success_auc"] - row["success_auc"]) <= 0.02, seq
        assert abs(got["precision_20px"] - row["precision_20px"]) <= 0.02, seq
    # the mean follows whatever sequences the shared set holds (baselines.jsonl), not a fixed number
    want_mean = sum(r["success_auc"] for r in base.values()) / len(base)
    assert abs(m["mean"]["csrt"]["success_auc"] - want_mean) <= 0.02
    for f in ("summary.md", "success.png", "precision.png"):
        assert (tmp_path / f).stat().st_size > 0


@pytest.mark.skipif(not (SOT / "Crossing").is_dir(), reason="shared/data/sot not present")
def test_companion_and_ablation_run_end_to_end(tmp_path):
    import torch

    torch.set_num_threads(1)
    rc = main(["eval", "--dataset", str(SOT), "--sequences", "Crossing", "--trackers", "companion,mil",
               "--max-frames", "8", "--init", "box,click", "--ablation", "--render", "--out", str(tmp_path),
               "--no-progress"])
    assert rc == 0
    m = json.loads((tmp_path / "metrics.json").read_text())
    names = set(m["mean"])
    assert {"companion", "companion-click", "mil", "companion(3,0,0)", "companion(3,3,4)", "companion+cap"} <= names
    for t, row in m["mean"].items():
        assert 0.0 <= row["success_auc"] <= 1.0 and row["frames"] == 8, t
        assert 0.0 <= row["false_tracking"] <= 1.0, t
        assert row["lost_recall"] is None or 0.0 <= row["lost_recall"] <= 1.0, t
    # box start (the peers' protocol): its first frame is the annotated box itself
    first = m["sequences"]["Crossing"]["companion"]["boxes"][0]
    gt0 = m["sequences"]["Crossing"]["mil"]["boxes"][0]
    assert max(abs(a - b) for a, b in zip(first, gt0)) < 1e-6
    text = (tmp_path / "summary.md").read_text()
    assert "Ablation" in text and "companion-click" in text and "false_tracking" in text
    assert (tmp_path / "render" / "Crossing.mp4").stat().st_size > 0


def test_bad_dataset_is_a_clear_error(tmp_path, capsys):
    assert main(["eval", "--dataset", str(tmp_path / "nope"), "--trackers", "mil", "--out", str(tmp_path)]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["eval", "--dataset", str(tmp_path), "--trackers", "mil", "--out", str(tmp_path)]) == 2
    assert main(["eval", "--dataset", str(tmp_path), "--trackers", "bogus", "--out", str(tmp_path)]) == 2
    assert main(["eval", "--dataset", str(tmp_path), "--trackers", "mil", "--init", "tap", "--out", str(tmp_path)]) == 2
    assert "--init" in capsys.readouterr().err
    assert main(["eval", "--dataset", str(tmp_path), "--trackers", "mil", "--starts", "0", "--out", str(tmp_path)]) == 2
    assert "--starts" in capsys.readouterr().err


@pytest.mark.skipif(not (SOT / "BMX3").is_dir(), reason="shared/data/sot not present")
def test_a_row_is_the_same_alone_or_beside_others(tmp_path):
    """The detector cache shared by the companion rows must not couple them: the click row beside
    the box row is the click row alone (each row keeps its own full-search schedule)."""
    def click_row(inits, out):
        args = ["eval", "--dataset", str(SOT), "--sequences", "BMX3", "--max-frames", "60", "--trackers",
                "companion", "--init", inits, "--out", str(out), "--no-progress"]
        assert main(args) == 0
        return json.loads((out / "metrics.json").read_text())["sequences"]["BMX3"]["companion-click"]

    alone, beside = click_row("click", tmp_path / "a"), click_row("box,click", tmp_path / "b")
    for k in ("success_auc", "precision_20px", "false_tracking", "lost_recall"):
        assert alone[k] == beside[k], k
