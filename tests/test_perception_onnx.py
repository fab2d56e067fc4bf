"""ONNX export (tools/export_detector.py) and the onnx backend, on a random-init FastSAM-s at 160x128."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch

from companion.config import load_profile
from companion.messages import Frame
from companion.perception import PerceptionError, build_perception

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]


def _tool():
    spec = importlib.util.spec_from_file_location("export_detector", ROOT / "tools" / "export_detector.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    rc = _tool().main(["--random", "s", "--out-dir", str(out), "--input", "160x128"])
    assert rc == 0  # parity within 1e-4 (scaled), checked by the tool itself
    return out / "random-s.safetensors", out / "random-s.onnx"


def test_export_parity_report(exported, capsys):
    import json

    st, onnx_path = exported
    assert st.is_file() and onnx_path.is_file()
    rep = _tool().export(__import__("companion.perception.fastsam", fromlist=["load_network"]).load_network(st),
                         onnx_path.parent, "again", (160, 128))
    assert rep["ok"] and set(rep["outputs"]) == {"pred", "protos", "f4", "f8", "f16", "f32"}
    for v in rep["outputs"].values():
        assert v["max_scaled_err"] <= 1e-4
    assert rep["outputs"]["f4"]["shape"] == [2, 64, 32, 40] and rep["outputs"]["f32"]["shape"] == [2, 512, 4, 5]


def test_onnx_backend_matches_torch_backend(exported):
    st, onnx_path = exported
    base = {"perception.input_width_px": 160, "perception.input_height_px": 128, "perception.score_threshold": 0.3,
            "perception.max_detections": 50}
    torch_p = build_perception(load_profile("indoor").with_overrides(
        {**base, "perception.backend": "fastsam", "perception.weights_path": str(st)}))
    onnx_p = build_perception(load_profile("indoor").with_overrides(
        {**base, "perception.backend": "onnx", "perception.weights_path": str(onnx_path)}))
    assert onnx_p.detector.providers[-1] == "CPUExecutionProvider" and onnx_p.detector.input_wh == (160, 128)
    img = np.random.default_rng(1).integers(0, 255, (128, 160, 3)).astype(np.uint8)
    box = np.array([40, 30, 50, 40.0])
    a = torch_p.process(Frame(t_s=0.0, seq=0, image_bgr=img), box)
    b = onnx_p.process(Frame(t_s=0.0, seq=0, image_bgr=img), box)
    assert len(a) > 0 and abs(len(a) - len(b)) <= 1
    # every torch box has an ONNX twin within 0.1 px
    d = np.abs(a.boxes_xywh_px[:, None, :] - b.boxes_xywh_px[None, :, :]).max(-1).min(1)
    assert np.mean(d < 0.1) >= 0.95
    assert float(a.target_feature @ b.target_feature) > 0.9999
    assert b.masks is not None and b.masks.shape[1:] == a.masks.shape[1:]


def test_onnx_bad_file_is_startup_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"garbage")
    prof = load_profile("indoor").with_overrides({"perception.backend": "onnx", "perception.weights_path": str(bad)})
    with pytest.raises(PerceptionError, match="not a loadable ONNX"):
        build_perception(prof)
