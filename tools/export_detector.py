#!/usr/bin/env python
"""Convert a FastSAM / YOLOv8-seg checkpoint to safetensors and to ONNX (feature maps as extra outputs).

    python tools/export_detector.py FastSAM-s.pt --out-dir weights/ [--input 960x544] [--opset 17]
    python tools/export_detector.py --random s --out-dir /tmp/x --input 160x128     # random weights

Writes ``<name>.safetensors`` (flat state dict, ultralytics key layout) and ``<name>.onnx``
(input ``images`` (batch, 3, H, W) RGB in [0, 1], dynamic batch; outputs pred, protos, f4, f8,
f16, f32), then runs the ONNX file on ONNX Runtime (CPU) with a 2-image batch and prints the
largest difference to torch for each output, absolute and scaled by the output's largest |value|.
Exit 1 when a scaled difference exceeds --tol (default 1e-4).  (Absolute differences of 1e-2 px
on 700-px boxes are float32 rounding: torch and ONNX Runtime are each that far from a float64
run of the same network.)  The checkpoint is read with the
restricted unpickler (no ultralytics, no code from the file runs).
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path


def parse_wh(s: str) -> tuple[int, int]:
    w, h = s.lower().split("x")
    return int(w), int(h)


def export(net, out_dir: Path, name: str, input_wh: tuple[int, int], opset: int = 17, tol: float = 1e-4,
           seed: int = 0) -> dict:
    import numpy as np
    import onnx
    import onnxruntime as ort
    import torch
    from safetensors.torch import save_file

    from companion.perception.yolov8 import OUTPUT_NAMES

    out_dir.mkdir(parents=True, exist_ok=True)
    st_path, onnx_path = out_dir / f"{name}.safetensors", out_dir / f"{name}.onnx"
    net = net.float().eval()
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(st_path),
              metadata={"size": net.size, "nc": str(net.nc), "format": "ultralytics-yolov8-seg"})

    class Outputs(torch.nn.Module):
        def __init__(self, n):
            super().__init__()
            self.n = n

        def forward(self, x):
            o = self.n(x)
            return tuple(o[k] for k in OUTPUT_NAMES)

    w, h = input_wh
    dummy = torch.rand(1, 3, h, w)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(Outputs(net).eval(), (dummy,), str(onnx_path), input_names=["images"], output_names=list(OUTPUT_NAMES),
                          dynamic_axes={"images": {0: "batch"}, **{k: {0: "batch"} for k in OUTPUT_NAMES}},
                          opset_version=opset, dynamo=False)
    net.eval()  # the legacy exporter restores the wrapper's mode on the whole tree
    model = onnx.load(str(onnx_path))
    for k, v in {"size": net.size, "nc": str(net.nc), "producer": "companion tools/export_detector.py"}.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.save(model, str(onnx_path))
    # parity on a 2-image batch (the live frame + masked copy case)
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(2, 3, h, w, generator=g)
    with torch.inference_mode():
        ref = net(x)
    sess = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    got = dict(zip(OUTPUT_NAMES, sess.run(None, {"images": x.numpy()})))
    report = {"safetensors": str(st_path), "onnx": str(onnx_path), "input_wh": [w, h], "tol": tol, "outputs": {}}
    ok = True
    for k in OUTPUT_NAMES:
        a, b = ref[k].numpy(), got[k]
        if a.shape != b.shape:
            report["outputs"][k] = {"shape_torch": a.shape, "shape_onnx": b.shape}
            ok = False
            continue
        d = np.abs(a - b)
        rel = float(d.max() / max(float(np.abs(a).max()), 1e-12))
        report["outputs"][k] = {"shape": list(a.shape), "max_abs_err": float(d.max()), "max_scaled_err": rel}
        ok &= rel <= tol
    report["ok"] = bool(ok)
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", nargs="?", help=".pt (torch zip) or .safetensors")
    ap.add_argument("--random", choices=["s", "x"], help="no checkpoint: random weights of this size")
    ap.add_argument("--out-dir", required=True)
    ap.add_argument("--name", default=None, help="output base name (default: the checkpoint's stem)")
    ap.add_argument("--input", default="960x544", type=parse_wh, help="network input WxH (multiples of 32)")
    ap.add_argument("--opset", type=int, default=17)
    ap.add_argument("--tol", type=float, default=1e-4)
    args = ap.parse_args(argv)
    import torch

    from companion.perception.errors import PerceptionError
    from companion.perception.fastsam import check_input_wh, load_network
    from companion.perception.yolov8 import YoloV8Seg, calibrate_batchnorm

    try:
        check_input_wh(args.input)
        if args.random:
            torch.manual_seed(0)
            w, h = args.input
            net = calibrate_batchnorm(YoloV8Seg(args.random, 1), torch.rand(2, 3, h, w))  # unit-scale activations
            name = args.name or f"random-{args.random}"
        elif args.checkpoint:
            net, name = load_network(args.checkpoint), args.name or Path(args.checkpoint).stem
        else:
            ap.error("give a checkpoint or --random s|x")
    except PerceptionError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    report = export(net, Path(args.out_dir), name, args.input, args.opset, args.tol)
    print(json.dumps(report, indent=1))
    for k, v in report["outputs"].items():
        print(f"{k}: max |onnx - torch| = {v.get('max_abs_err')}  (scaled {v.get('max_scaled_err')})")
    print("parity OK" if report["ok"] else f"parity FAILED (tol {args.tol})")
    return 0 if report["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
