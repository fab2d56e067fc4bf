#!/usr/bin/env python
"""Class-agnostic recall of the embedded proposals on the annotated sequences under shared/data/sot.

    python tools/recall_embedded.py [--data DIR] [--every K] [--long-side 480] [--max-detections N]
                                    [--gated-region] [--json FILE]

Per sequence: recall@0.5 / @0.7 with full-frame proposals and gated by the previous annotated box
(plus the native-resolution window search), the mean best IoU and the number of proposals.
With --max-detections, only the top-N proposals by score are kept (what the Perception returns).
With --gated-region, the gated search covers only the gate's region at frame scale (the tracking
path between full-frame searches, ``ProposalGenerator.propose(..., full=False)``).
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
    ap.add_argument("--every", type=int, default=1, help="use every K-th frame")
    ap.add_argument("--long-side", type=int, default=480, help="proposal input long side (px)")
    ap.add_argument("--max-detections", type=int, default=0, help="keep the top-N by score (0: all)")
    ap.add_argument("--gated-region", action="store_true",
                    help="gated proposals from the gate's region only (the tracking path's cheap frames)")
    ap.add_argument("--sequences", nargs="*", default=None)
    ap.add_argument("--json", default=None, help="also write the rows as JSON here")
    args = ap.parse_args(argv)
    from companion.perception.proposals import ProposalGenerator
    from companion.perception.recall import sequence_recall

    gen = ProposalGenerator(long_side_px=args.long_side)

    def propose(img, prior):
        b, s = gen.propose(img, prior, full=not args.gated_region or prior is None)
        if args.max_detections and len(b) > args.max_detections:
            b = b[np.argsort(-s, kind="stable")[: args.max_detections]]
        return b

    data = Path(args.data)
    if not data.is_dir():
        print(f"no data at {data}", file=sys.stderr)
        return 2
    seqs = args.sequences or sorted(p.name for p in data.iterdir() if (p / "groundtruth_rect.txt").is_file())
    rows = [sequence_recall(data / s, propose, every=args.every) for s in seqs]
    keys = [k for k in rows[0] if k != "sequence"]
    tot = sum(r["frames"] for r in rows)
    mean = {"sequence": "ALL (frame-weighted)", "frames": tot}
    for k in keys[1:]:
        mean[k] = round(sum(r[k] * r["frames"] for r in rows) / max(tot, 1), 3)
    for r in rows + [mean]:
        print(json.dumps(r))
    if args.json:
        Path(args.json).write_text(json.dumps({"args": vars(args), "rows": rows, "mean": mean}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
