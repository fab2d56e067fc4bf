"""The paper's detector format: a genuine ultralytics 8.0.120 FastSAM-s checkpoint (random weights) and
ultralytics' own outputs on one real frame (``../shared/data/models/fastsam-format``, read in place).

Loaded through the product's path (``build_perception`` / ``load_network``), our network reproduces
ultralytics' raw outputs; ``detect()`` runs end to end on the frame; ``tools/export_detector.py``
converts the checkpoint.  FastSAM-x has no shared file: a -x checkpoint is saved here the way
ultralytics 8.0.120 pickles one (same classes, same module paths, the same ``getattr`` global).
"""

from __future__ import annotations

import importlib.util
import pickletools
import sys
import types
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from companion.config import load_profile
from companion.perception import build_perception
from companion.perception.base import box_centres, features_at
from companion.perception.decode import decode, masks_from_protos, to_image_xywh
from companion.perception.fastsam import load_network
from companion.perception.yolov8 import YoloV8Seg

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
FMT = ROOT.parent / "shared" / "data" / "models" / "fastsam-format"
CKPT = FMT / "yolov8s-seg-ultralytics-8.0.120-random.pt"
pytestmark = pytest.mark.skipif(not CKPT.is_file(), reason="../shared/data/models/fastsam-format not beside the checkout")


def pickle_globals(path: Path) -> set[str]:
    """Every global a torch zip checkpoint's pickle names (protocol 2: GLOBAL opcodes)."""
    with zipfile.ZipFile(path) as zf:
        (name,) = [n for n in zf.namelist() if n.endswith("/data.pkl")]
        data = zf.read(name)
    return {arg for op, arg, _ in pickletools.genops(data) if op.name == "GLOBAL"}


@pytest.fixture(scope="module")
def perc():
    # random weights: every class score lies below 0.0132 (ultralytics' own output), so the threshold
    # is lowered to see detections; 960x544 network input and 1 torch thread are the profile's
    prof = load_profile("indoor").with_overrides({"perception.backend": "fastsam", "perception.weights_path": str(CKPT),
                                                  "perception.score_threshold": 0.01})
    return build_perception(prof)


@pytest.fixture(scope="module")
def frame():
    img = cv2.imread(str(FMT / "input_960x544.png"))
    assert img is not None and img.shape == (544, 960, 3)
    return img


@pytest.fixture(scope="module")
def raw(perc, frame):
    """The product detector's own forward (letterbox, BGR -> RGB, / 255) on the frame."""
    out, lbs = perc.detector.forward([frame])
    return {k: v.float().numpy() for k, v in out.items()}, lbs[0]


def test_fixture_is_the_genuine_case_and_loads(perc):
    assert "__builtin__ getattr" in pickle_globals(CKPT)  # what 8.0.x's Segment head holds: Detect.forward
    net = load_network(CKPT)
    assert (net.size, net.nc) == ("s", 1) and sum(p.numel() for p in net.parameters()) == 11_790_483
    ours = perc.detector.net.state_dict()
    assert perc.detector.name == "fastsam-s" and set(ours) == set(net.state_dict())
    assert all(torch.equal(v, ours[k]) for k, v in net.state_dict().items())


def test_raw_outputs_match_ultralytics(raw):
    out, lb = raw
    assert (lb.r, lb.pad_x, lb.pad_y) == (1.0, 0.0, 0.0)  # 960x544 goes in unscaled, as in the reference
    for key, ref_file in (("pred", "pred_s.npy"), ("protos", "protos_s.npy")):
        ref = np.load(FMT / ref_file)
        got = out[key]
        assert got.shape == ref.shape, key
        scale = float(np.abs(ref).max())
        diff = float(np.abs(got - ref).max())
        print(f"{key} {got.shape}: max |ours - ultralytics| = {diff:.3g} (output scale {scale:.4g}, "
              f"scaled {diff / scale:.3g})")
        assert diff <= 1e-4 * scale, key


def test_detect_end_to_end_on_the_frame(perc, frame, raw):
    det = perc.detector
    (d,) = det.detect([frame])
    n = len(d.scores)
    assert 0 < n <= det.max_detections and d.boxes_xywh_px.shape == (n, 4) and d.boxes_xywh_px.dtype == np.float32
    b = d.boxes_xywh_px
    assert np.all(b[:, 2:] >= 1) and np.all(b[:, :2] >= 0)
    assert np.all(b[:, 0] + b[:, 2] <= 960 + 1e-3) and np.all(b[:, 1] + b[:, 3] <= 544 + 1e-3)
    assert np.all((d.scores > det.score_threshold) & (d.scores <= 1)) and np.all(np.diff(d.scores) <= 0)
    assert d.masks is not None and d.masks.shape == (n, 136, 240) and d.masks.dtype == bool and d.masks.any()
    assert [tuple(m.shape) for m in d.maps.maps] == [(64, 136, 240), (128, 68, 120), (256, 34, 60), (512, 17, 30)]
    feats = features_at(d.maps, box_centres(b))
    assert feats.shape == (n, 960) and np.allclose(np.linalg.norm(feats, axis=1), 1, atol=1e-5)
    # every detection is one of ultralytics' own candidates (its raw outputs decoded without NMS), with the
    # same score and mask.  (Which candidates NMS keeps is not compared: random weights put the 510 scores
    # above 0.01 on only 134 distinct values, so a 5e-8 difference reorders ties.)
    ref_pred, ref_protos = np.load(FMT / "pred_s.npy")[0], np.load(FMT / "protos_s.npy")[0]
    cand, cand_s, cand_c = decode(ref_pred, 1, det.score_threshold, 1.0, 10 ** 6)
    assert len(cand) == int((ref_pred[4] > det.score_threshold).sum())
    dist = np.abs(to_image_xywh(cand, raw[1])[None] - b[:, None]).max(-1)
    twin = dist.argmin(1)
    assert dist[np.arange(n), twin].max() < 0.05 and np.abs(cand_s[twin] - d.scores).max() < 1e-6
    ref_masks = masks_from_protos(cand_c[twin], ref_protos, cand[twin], raw[1])
    iou = (ref_masks & d.masks).sum((1, 2)) / np.maximum((ref_masks | d.masks).sum((1, 2)), 1)
    assert iou.min() >= 0.999


def _export_tool():
    spec = importlib.util.spec_from_file_location("export_detector", ROOT / "tools" / "export_detector.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_export_tool_from_the_fixture(tmp_path, capsys):
    from onnx import load as onnx_load

    rc = _export_tool().main([str(CKPT), "--out-dir", str(tmp_path), "--input", "320x192"])
    printed = capsys.readouterr().out
    assert rc == 0 and "parity OK" in printed and "pred: max |onnx - torch|" in printed
    stem = CKPT.stem
    net = load_network(tmp_path / f"{stem}.safetensors")  # the safetensors holds exactly the checkpoint's tensors
    ref = load_network(CKPT).state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in net.state_dict().items())
    meta = {p.key: p.value for p in onnx_load(str(tmp_path / f"{stem}.onnx")).metadata_props}
    assert meta["size"] == "s" and meta["nc"] == "1"
    print("\n".join(line for line in printed.splitlines() if "max |onnx - torch|" in line))  # shown with -s


# ------------------------------------------------------------------ FastSAM-x: saved the way ultralytics 8.0.120 saves
def save_like_ultralytics_8_0(net: YoloV8Seg, path: Path) -> None:
    """``torch.save`` of the trainer's dict with our modules posing as ultralytics 8.0.120's classes.

    The same module paths, a ``Concat`` module in each concat slot, one shared ``SiLU`` as every
    Conv's ``act``, ``stride`` / ``args`` / ``names`` on the model, and the Segment head's
    ``detect = Detect.forward`` (protocol 2 pickles it as ``getattr(Detect, "forward")``).  The fake
    ``ultralytics`` modules are gone again before the file is loaded.
    """
    from companion.perception import yolov8

    class SegmentationModel(torch.nn.Module):
        pass

    class Concat(torch.nn.Module):
        pass

    class Detect(torch.nn.Module):
        def forward(self, x):
            raise NotImplementedError

    where = {SegmentationModel: "ultralytics.nn.tasks", Concat: "ultralytics.nn.modules.conv",
             yolov8.Conv: "ultralytics.nn.modules.conv", Detect: "ultralytics.nn.modules.head",
             yolov8.Segment: "ultralytics.nn.modules.head",
             **{c: "ultralytics.nn.modules.block" for c in (yolov8.C2f, yolov8.Bottleneck, yolov8.SPPF, yolov8.DFL,
                                                             yolov8.Proto)}}
    mods = {m: types.ModuleType(m) for m in ("ultralytics", "ultralytics.nn", "ultralytics.nn.modules", *where.values())}
    saved = [(c, c.__module__, c.__qualname__) for c in where]
    for c, m in where.items():
        c.__module__, c.__qualname__ = m, c.__name__
        setattr(mods[m], c.__name__, c)
    Detect.forward.__module__, Detect.forward.__qualname__ = "ultralytics.nn.modules.head", "Detect.forward"
    convs = [m for m in net.modules() if isinstance(m, yolov8.Conv)]
    sys.modules.update(mods)
    try:
        silu = torch.nn.SiLU()
        for m in convs:
            m.act = silu
        root = SegmentationModel()
        root.model = torch.nn.Sequential(*[Concat() if isinstance(m, torch.nn.Identity) else m for m in net.model])
        root.model[22].detect = Detect.forward
        root.names, root.args, root.stride = {0: "object"}, {"task": "segment"}, torch.tensor([8.0, 16.0, 32.0])
        root.half()
        torch.save({"epoch": -1, "best_fitness": None, "model": root, "ema": None, "updates": None, "optimizer": None,
                    "train_args": {"task": "segment", "imgsz": 1024}, "date": "2023-06-22", "version": "8.0.120"}, path)
    finally:
        for name in mods:
            del sys.modules[name]
        for c, mod, qn in saved:
            c.__module__, c.__qualname__ = mod, qn
        for m in convs:
            del m.act
        del net.model[22].detect
        net.float()


def test_fastsam_x_checkpoint_in_the_ultralytics_format(tmp_path):
    torch.manual_seed(0)
    net = YoloV8Seg("x", 1).eval()
    with torch.no_grad():  # random BN statistics, as SOURCE.txt describes for the shared -s file
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2), m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5), m.bias.uniform_(-0.1, 0.1)
    path = tmp_path / "FastSAM-x-format.pt"
    save_like_ultralytics_8_0(net, path)
    assert "ultralytics" not in sys.modules
    assert pickle_globals(path) == pickle_globals(CKPT)  # the genuine file's globals, getattr included
    loaded = load_network(path, "x")
    assert loaded.size == "x" and sum(p.numel() for p in loaded.parameters()) == sum(p.numel() for p in net.parameters())
    ref = net.half().float()  # the file holds fp16
    x = torch.rand(1, 3, 128, 160)
    with torch.inference_mode():
        a, b = ref(x), loaded(x)
    for k in a:
        assert torch.equal(a[k], b[k]), k
