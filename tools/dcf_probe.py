"""The bare learned-online layer on annotated video (no detector, no other layer): box start, the
DCF of companion/tracking/learned.py alone, optionally with a 3-scale search.  Prints per sequence
the success AUC / P@20 and how well its confidence separates on- from off-target frames.

    python tools/dcf_probe.py --dataset ../shared/data/sot [--scales 3] [--eta 0.02] [--sequences A,B]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from companion.eval.datasets import find_sequences
from companion.eval.metrics import frame_ious, sequence_metrics
from companion.tracking.learned import DeepDcf


def run(seq, scales, eta, reg, factor):
    d = DeepDcf(factor, reg, eta)
    box = seq.gt_xywh[0].copy()
    d.start(seq.image(0), box)
    preds, peaks, psrs = [box.copy()], [1.0], [99.0]
    for i in range(1, len(seq)):
        img = seq.image(i)
        best = None
        for s in scales:
            b = box.copy()
            c = b[:2] + b[2:] / 2
            b[2:] *= s
            b[:2] = c - b[2:] / 2
            r = d.locate(img, b)
            if best is None or r.peak * (1.0 if s == 1 else 0.98) > best[0].peak * (1.0 if best[1] == 1 else 0.98):
                best = (r, s, d._last)
        r, s, d._last = best
        box = r.box
        d.learn(box)
        preds.append(box.copy())
        peaks.append(r.peak)
        psrs.append(r.psr)
    preds = np.array(preds)
    m = sequence_metrics(preds, seq.gt_xywh)
    iou = frame_ious(preds, seq.gt_xywh)
    return m, iou, np.array(peaks), np.array(psrs)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--sequences")
    ap.add_argument("--scales", type=int, default=1)
    ap.add_argument("--eta", type=float, default=0.02)
    ap.add_argument("--reg", type=float, default=1e-2)
    ap.add_argument("--factor", type=float, default=3.0)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    scales = (1.0,) if a.scales == 1 else (1 / 1.05, 1.0, 1.05)
    rows = []
    allv = []
    for seq in find_sequences(a.dataset, a.sequences.split(",") if a.sequences else None):
        m, iou, pk, ps = run(seq, scales, a.eta, a.reg, a.factor)
        keep = np.all(np.isfinite(seq.gt_xywh), axis=1)
        on = keep & (iou >= 0.1)
        allv.append((on, pk, ps))
        rows.append((seq.name, m["success_auc"], m["precision_20px"]))
        print(f"{seq.name:12s} AUC {m['success_auc']:.3f} P@20 {m['precision_20px']:.3f} "
              f"peak on {np.median(pk[on]) if on.any() else float('nan'):.2f} off {np.median(pk[~on]) if (~on).any() else float('nan'):.2f} "
              f"psr on {np.median(ps[on]) if on.any() else float('nan'):.1f} off {np.median(ps[~on]) if (~on).any() else float('nan'):.1f}",
              flush=True)
    print(json.dumps({"mean_auc": float(np.mean([r[1] for r in rows])), "mean_p20": float(np.mean([r[2] for r in rows]))}))


if __name__ == "__main__":
    main()
