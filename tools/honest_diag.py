"""Dev tool (issue 13 item 6, honest state): run companion on sequences as `companion eval` does
(CompanionAdapter + CachingDetector) and write, per frame, the tracker's state and the layers'
signals (learned layer's PSR / peak, template confidence, agreement IoUs, memory cosine, score) next
to the IoU with the annotation, so a state rule can be studied offline.

  PYTHONPATH=. nice -n 10 python tools/honest_diag.py --dataset ../shared/data/sot --out DIR [--sequences a,b] [--set k=v]

Writes DIR/<seq>.jsonl (one line per frame) and DIR/metrics.json (companion's per-sequence metrics).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--sequences", default="")
    ap.add_argument("--profile", default="indoor")
    ap.add_argument("--init", default="box")
    ap.add_argument("--set", action="append", default=[])
    a = ap.parse_args(argv)

    import companion.tracking as ct
    from companion.config import load_profile
    from companion.eval.datasets import find_sequences
    from companion.eval.runner import CachingDetector, CompanionAdapter, run_tracker_on_sequence
    from companion.perception import build_perception
    from companion.tracking.scoring import iou_one_to_many

    base = load_profile(a.profile)
    if a.set:
        base = base.with_overrides({k: json.loads(v) for k, v in (s.split("=", 1) for s in a.set)})

    rows: list[dict] = []

    class Diag(ct.Tracker):
        def _commit(self, detections, t, tmpl_box, tmpl_conf, use_tmpl, dcf_res=None, image_bgr=None):
            prev_box = None if self._last_box is None else self._last_box.copy()
            prev_state = self.state.value
            est, lb = super()._commit(detections, t, tmpl_box, tmpl_conf, use_tmpl, dcf_res, image_bgr)
            r = {"prev_state": prev_state, "state": est.state.value, "box": [float(x) for x in est.box_xywh_px],
                 "n_props": int(len(detections.boxes_xywh_px)), "score": float(self._score),
                 "terms": {k: float(v) for k, v in self.last_terms.items()}}
            if dcf_res is not None:
                r["psr"] = float(dcf_res.psr)
                r["peak"] = float(dcf_res.peak)
                r["dcf_iou_est"] = float(iou_one_to_many(dcf_res.box, est.box_xywh_px[None])[0])
                resp = np.asarray(dcf_res.response, float)
                i0, j0 = np.unravel_index(int(np.argmax(resp)), resp.shape)
                m = np.ones(resp.shape, bool)
                rr, cc = np.arange(i0 - 3, i0 + 4) % resp.shape[0], np.arange(j0 - 3, j0 + 4) % resp.shape[1]
                m[np.ix_(rr, cc)] = False
                r["second_peak"] = float(resp[m].max() / max(resp[i0, j0], 1e-9))
            if tmpl_box is not None:
                r["tconf"] = float(tmpl_conf)
                r["tmpl_iou_est"] = float(iou_one_to_many(tmpl_box, est.box_xywh_px[None])[0])
                if dcf_res is not None:
                    r["tmpl_iou_dcf"] = float(iou_one_to_many(tmpl_box, dcf_res.box[None])[0])
            if self.colour is not None and self.colour.model is not None:
                from companion.tracking.colour import colour_hist, similarity

                h = colour_hist(image_bgr, est.box_xywh_px)
                r["colour"] = None if h is None else similarity(self.colour.model, h)
                r["colour_level"] = self.colour.level
            if prev_box is not None:
                r["area_ratio"] = float(est.box_xywh_px[2] * est.box_xywh_px[3] / max(prev_box[2] * prev_box[3], 1.0))
            rows.append(r)
            return est, lb

    ct.Tracker = Diag
    perception = build_perception(base)
    perception.detector = CachingDetector(perception.detector)
    seqs = find_sequences(a.dataset, a.sequences.split(",") if a.sequences else None)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    allm = {}
    for seq in seqs:
        t0 = time.perf_counter()
        images = [seq.image(i) for i in range(len(seq))]
        perception.detector.clear()
        rows.clear()
        adapter = CompanionAdapter(base, perception, init=a.init)
        m = run_tracker_on_sequence(adapter, seq, images, 0.0)
        boxes = np.asarray(m["boxes"])
        from companion.eval.metrics import frame_ious

        ious = frame_ious(boxes, np.nan_to_num(seq.gt_xywh, nan=0.0), np.asarray(m["failed"], bool))
        gt_ok = np.all(np.isfinite(seq.gt_xywh), axis=1)
        with open(out / f"{seq.name}.jsonl", "w") as f:
            for i in range(len(images)):
                r = {"i": i, "iou": float(ious[i]), "gt": bool(gt_ok[i]), "reported": int(m["reported"][i])}
                if i >= 1 and i - 1 < len(rows):
                    r.update(rows[i - 1])
                f.write(json.dumps(r) + "\n")
        allm[seq.name] = {k: m[k] for k in ("success_auc", "precision_20px", "false_tracking", "lost_recall", "states")}
        print(seq.name, json.dumps(allm[seq.name]), f"{time.perf_counter() - t0:.0f}s", file=sys.stderr, flush=True)
        (out / "metrics.json").write_text(json.dumps(allm, indent=1))
    keys = ("success_auc", "precision_20px", "false_tracking")
    mean = {k: float(np.mean([v[k] for v in allm.values()])) for k in keys}
    lr = [v["lost_recall"] for v in allm.values() if v["lost_recall"] is not None]
    mean["lost_recall"] = float(np.mean(lr)) if lr else None
    allm["_mean"] = mean
    (out / "metrics.json").write_text(json.dumps(allm, indent=1))
    print("mean", json.dumps(mean), file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
