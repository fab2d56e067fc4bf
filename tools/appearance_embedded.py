#!/usr/bin/env python
"""How much the embedded backend's appearance features help pick the target, per backbone input size.

    python tools/appearance_embedded.py [--sizes 480x272 384x224 320x192 320x192:crop64] [--every 3]
                                        [--full-every N] [--json FILE]

A size ``WxH:cropM`` takes the masked features from the tracking path's crop (box + M network px,
``EmbeddedDetector.detect_masked``) instead of the whole masked frame; ``--full-every N`` searches
the whole frame for proposals only every N-th frame (the gate's region between).

On each annotated sequence (shared/data/sot): the memory is the tracker's F_mem (alpha 0.9) of the
features re-extracted from the target-masked copy at the annotated box (the paper's re-feed); on
each frame, among the proposals gated by the previous annotated box, the one with the highest
cosine to the memory is taken.  Reported: the share of frames where it has IoU >= 0.5 with the
annotation ("top1"), next to the share where ANY gated proposal does ("recall", the ceiling) and
the share a random gated proposal reaches ("chance").  Frames are resized to 960 px wide first
(like a 544x960 camera).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=str(here.parent / "shared" / "data" / "sot"))
    ap.add_argument("--sizes", nargs="+", default=["480x272", "384x224", "320x192"])
    ap.add_argument("--every", type=int, default=3)
    ap.add_argument("--full-every", type=int, default=1, help="full-frame proposal search every N-th frame")
    ap.add_argument("--live-region", action="store_true", help="crop variants: live backbone on the gate region only "
                                                                "between full searches")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    import cv2
    import torch

    from companion.perception.base import RawDetections, box_centres, clip_box, features_at, masked_copy
    from companion.perception.embedded import EmbeddedDetector
    from companion.perception.proposals import iou_xywh
    from companion.perception.recall import read_groundtruth

    data = Path(args.data)
    seqs = sorted(p for p in data.iterdir() if (p / "groundtruth_rect.txt").is_file())
    out = {"sizes": {}}
    for size in args.sizes:
        dims, _, crop = size.partition(":crop")
        w, h = (int(v) for v in dims.split("x"))
        det = EmbeddedDetector(feature_input_wh=(w, h), parallel=False, masked_crop=bool(crop),
                               masked_crop_margin_px=int(crop or 0), full_search_every=args.full_every,
                               live_region=args.live_region)
        tot = {"frames": 0, "top1": 0, "recall": 0, "chance": 0.0}
        per = {}
        for seq in seqs:
            gt = read_groundtruth(seq / "groundtruth_rect.txt")
            files = sorted((seq / "img").iterdir())
            mem = None
            st = {"frames": 0, "top1": 0, "recall": 0, "chance": 0.0}
            for i in range(0, min(len(files), len(gt)), args.every):
                if not np.all(np.isfinite(gt[i])):
                    continue
                img = cv2.imread(str(files[i]))
                s = 960.0 / img.shape[1]
                img = cv2.resize(img, (960, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
                box = gt[i] * s
                prev = gt[i - args.every] * s if i >= args.every and np.all(np.isfinite(gt[i - args.every])) else None
                if crop:
                    bc = clip_box(box, (img.shape[1], img.shape[0]))
                    r0 = det.detect_masked(img, bc, prior_box_xywh_px=prev)
                    raws = [r0, RawDetections(r0.boxes_xywh_px, r0.scores, r0.target_maps)]
                else:
                    images = [img, masked_copy(img, box, det.mask_fill_bgr)]
                    raws = det.detect(images, prior_box_xywh_px=prev, need_boxes=[prev is not None, False])
                if prev is not None and mem is not None:
                    r = raws[0]
                    b = r.boxes_xywh_px[r.priority]
                    if len(b):
                        f = features_at(r.maps, box_centres(b))
                        ious = iou_xywh(box[None], b)[0]
                        st["frames"] += 1
                        st["top1"] += int(ious[int(np.argmax(f @ mem))] >= 0.5)
                        st["recall"] += int(ious.max() >= 0.5)
                        st["chance"] += float(np.mean(ious >= 0.5))
                tf = features_at(raws[1].maps, box_centres(box[None]))[0]
                mem = tf if mem is None else 0.9 * mem + 0.1 * tf
                mem = mem / max(np.linalg.norm(mem), 1e-12)
            per[seq.name] = {k: (round(v / max(st["frames"], 1), 3) if k != "frames" else v) for k, v in st.items()}
            for k in tot:
                tot[k] += st[k]
        n = max(tot["frames"], 1)
        out["sizes"][size] = {"per_sequence": per, "all": {"frames": tot["frames"], "top1": round(tot["top1"] / n, 3),
                                                             "recall": round(tot["recall"] / n, 3),
                                                             "chance": round(tot["chance"] / n, 3)}}
        print(size, json.dumps(out["sizes"][size]["all"]), json.dumps(per), flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
