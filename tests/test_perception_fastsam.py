"""FastSAM (YOLOv8-seg) backend with random weights: layout, counts, shapes, checkpoints, safety."""

from __future__ import annotations

import os
import pickle
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

from companion.config import load_profile
from companion.messages import Frame
from companion.perception import PerceptionError, build_perception
from companion.perception.checkpoint import load_state_dict
from companion.perception.decode import letterbox, nms_xyxy
from companion.perception.fastsam import FastSamDetector, load_network
from companion.perception.yolov8 import YoloV8Seg

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def net_s():
    torch.manual_seed(0)
    net = YoloV8Seg("s", 1).eval()
    # make the heads' outputs non-trivial: random BN statistics like a trained network
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return net


def test_layout_and_parameter_count(net_s):
    sd = net_s.state_dict()
    keys = list(sd)
    assert len(keys) == 417
    assert keys[0] == "model.0.conv.weight" and any(k.startswith("model.22.proto.") for k in keys)
    assert keys[-1].startswith("model.22.")
    assert sum(p.numel() for p in net_s.parameters()) == 11_790_483


def test_shapes_at_every_stride_544x960(net_s):
    with torch.inference_mode():
        out = net_s(torch.rand(1, 3, 544, 960))
    assert tuple(out["f4"].shape) == (1, 64, 136, 240)
    assert tuple(out["f8"].shape) == (1, 128, 68, 120)
    assert tuple(out["f16"].shape) == (1, 256, 34, 60)
    assert tuple(out["f32"].shape) == (1, 512, 17, 30)
    assert tuple(out["protos"].shape) == (1, 32, 136, 240)
    assert tuple(out["pred"].shape) == (1, 4 + 1 + 32, 68 * 120 + 34 * 60 + 17 * 30)


def _ultralytics_like_checkpoint(net: YoloV8Seg, path: Path, whole_module: bool) -> None:
    """torch.save in the ultralytics layout; optionally a whole pickled module whose classes live in
    a fake `ultralytics.nn.tasks` module (removed again before loading: the loader must not need it)."""
    if not whole_module:
        sd = {k: v.half() if v.is_floating_point() else v for k, v in net.state_dict().items()}
        torch.save({"model": sd, "train_args": {"imgsz": 1024}, "date": "2023-06-01", "version": "8.0.120"}, path)
        return
    from companion.perception import yolov8

    fake = types.ModuleType("ultralytics.nn.tasks")

    class SegmentationModel(torch.nn.Module):
        pass

    ours = [SegmentationModel, yolov8.Conv, yolov8.C2f, yolov8.Bottleneck, yolov8.SPPF, yolov8.DFL, yolov8.Proto,
            yolov8.Segment]
    saved = [(c, c.__module__, c.__qualname__) for c in ours]
    for c in ours:  # pretend every class is ultralytics' own, as in an official checkpoint
        c.__module__, c.__qualname__ = "ultralytics.nn.tasks", c.__name__
        setattr(fake, c.__name__, c)
    fakes = {"ultralytics": types.ModuleType("ultralytics"), "ultralytics.nn": types.ModuleType("ultralytics.nn"),
             "ultralytics.nn.tasks": fake}
    sys.modules.update(fakes)
    try:
        root = SegmentationModel()
        root.model = torch.nn.Sequential(*[m for m in net.model])  # keys model.N...
        root.names = {0: "object"}
        root.half()
        torch.save({"model": root, "ema": None, "optimizer": None, "train_args": {"task": "segment"}}, path)
    finally:
        for name in fakes:
            del sys.modules[name]
        for c, mod, qn in saved:
            c.__module__, c.__qualname__ = mod, qn
        net.float()


@pytest.mark.parametrize("whole_module", [False, True])
def test_checkpoint_round_trip_same_outputs(net_s, tmp_path, whole_module):
    path = tmp_path / "FastSAM-s.pt"
    _ultralytics_like_checkpoint(net_s, path, whole_module)
    assert "ultralytics" not in sys.modules
    sd = load_state_dict(path)
    assert len(sd) == 417 and all(v.dtype != torch.float16 for v in sd.values())
    loaded = load_network(path, "s")
    ref = YoloV8Seg("s", 1).eval()
    ref.load_state_dict({k: v.half().float() if v.is_floating_point() else v for k, v in net_s.state_dict().items()})
    x = torch.rand(1, 3, 128, 160)
    with torch.inference_mode():
        a, b = ref(x), loaded(x)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_safetensors_round_trip(net_s, tmp_path):
    from safetensors.torch import save_file

    path = tmp_path / "fastsam-s.safetensors"
    save_file({k: v.contiguous() for k, v in net_s.state_dict().items()}, str(path))
    loaded = load_network(path)
    x = torch.rand(1, 3, 64, 96)
    with torch.inference_mode():
        assert torch.equal(net_s(x)["pred"], loaded(x)["pred"])


def test_malicious_pickle_runs_no_code(tmp_path):
    marker = tmp_path / "pwned"

    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    zipped = tmp_path / "evil.pt"
    torch.save({"model": Evil()}, zipped)
    raw = tmp_path / "evil_raw.pt"
    raw.write_bytes(pickle.dumps({"model": Evil()}))
    with pytest.raises(PerceptionError, match="refused global"):
        load_state_dict(zipped)
    with pytest.raises(PerceptionError):
        load_state_dict(raw)
    # an eval / getattr escape through builtins is refused as well
    class Evil2:
        def __reduce__(self):
            return (eval, (f"open({str(marker)!r}, 'w')",))

    torch.save({"model": Evil2()}, zipped)
    with pytest.raises(PerceptionError, match="refused global"):
        load_state_dict(zipped)
    assert not marker.exists()


def test_wrong_shape_and_corrupt_weights_are_startup_errors(net_s, tmp_path):
    sd = dict(net_s.state_dict())
    sd["model.22.proto.cv1.conv.weight"] = torch.zeros(3, 3, 3, 3)
    bad = tmp_path / "bad.pt"
    torch.save(sd, bad)
    with pytest.raises(PerceptionError, match="does not fit"):
        load_network(bad)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00" * 100)
    with pytest.raises(PerceptionError):
        load_network(junk)
    small = tmp_path / "x-but-s.pt"
    torch.save(net_s.state_dict(), small)
    prof = load_profile("indoor").with_overrides({"perception.backend": "fastsam", "perception.model_size": "x",
                                                  "perception.weights_path": str(small)})
    with pytest.raises(PerceptionError, match="FastSAM-s"):
        build_perception(prof)


def test_nms_and_letterbox():
    boxes = np.array([[0, 0, 10, 10], [1, 1, 11, 11], [20, 20, 30, 30]], np.float32)
    keep = nms_xyxy(boxes, np.array([0.9, 0.8, 0.7], np.float32), 0.5, 10)
    assert keep.tolist() == [0, 2]
    img, lb = letterbox(np.zeros((720, 1280, 3), np.uint8), (960, 544))
    assert img.shape == (544, 960, 3) and abs(lb.r - 0.75) < 1e-9 and lb.pad_y == 2.0 and lb.pad_x == 0.0


def test_fastsam_perception_end_to_end(net_s, tmp_path):
    path = tmp_path / "s.pt"
    torch.save({"model": net_s.state_dict()}, path)
    prof = load_profile("indoor").with_overrides({"perception.backend": "fastsam", "perception.weights_path": str(path),
                                                  "perception.input_width_px": 160, "perception.input_height_px": 128,
                                                  "perception.score_threshold": 0.0, "perception.max_detections": 20})
    perc = build_perception(prof)
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (90, 150, 3)).astype(np.uint8)
    d = perc.process(Frame(t_s=0.0, seq=3, image_bgr=img), np.array([30, 20, 40, 30.0]))
    assert 0 < len(d) <= 20 and d.features.shape == (len(d), 64 + 128 + 256 + 512)
    assert np.allclose(np.linalg.norm(d.features, axis=1), 1, atol=1e-5)
    assert d.target_feature.shape == (960,)
    b = d.boxes_xywh_px
    assert np.all(b[:, 0] >= 0) and np.all(b[:, 0] + b[:, 2] <= 150 + 1e-3) and np.all(b[:, 1] + b[:, 3] <= 90 + 1e-3)
    assert d.masks is not None and d.masks.shape[0] == len(d) and d.masks.dtype == bool
    # masks cover the image area (letterbox padding cut away): 90x150 -> r = 160/150, proto 1/4
    assert abs(d.masks.shape[2] - 40) <= 1 and abs(d.masks.shape[1] - 24) <= 1
