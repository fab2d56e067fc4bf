"""Class-agnostic recall of the embedded proposals on the real annotated sequences (shared/data/sot).

Full numbers (every frame): ``python tools/recall_embedded.py``.  Here every 15th frame, so it stays
fast.  The test runs over whatever sequences the shared set holds (11 since 2026-12-15), so its floors
are set-level: measured on the 11 at every 15th frame, full-frame 0.770 and gated 0.809 frame-weighted,
the weakest clip Jogging-1 (352x288, a pole and a person at OTB's low resolution) 0.333 / 0.300.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.perception.proposals import ProposalGenerator
from companion.perception.recall import read_groundtruth, sequence_recall

SOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sot"
SEQS = sorted(p.name for p in SOT.iterdir() if (p / "groundtruth_rect.txt").is_file()) if SOT.is_dir() else []


def test_groundtruth_is_converted_to_zero_based(tmp_path):
    f = tmp_path / "gt.txt"
    f.write_text("1,1,10,20\n5\t6\t7\t8\nNaN,NaN,NaN,NaN\n3,4,0,0\n")
    gt = read_groundtruth(f)
    assert np.allclose(gt[0], [0, 0, 10, 20]) and np.allclose(gt[1], [4, 5, 7, 8])
    assert np.isnan(gt[2]).all() and np.isnan(gt[3]).all()


@pytest.mark.skipif(not SEQS, reason="shared/data/sot not present")
def test_embedded_recall_on_real_sequences():
    gen = ProposalGenerator(long_side_px=480)
    rows = [sequence_recall(SOT / s, lambda img, prior: gen.propose(img, prior)[0], every=15) for s in SEQS]
    n = sum(r["frames"] for r in rows)
    full = sum(r["full_recall@0.5"] * r["frames"] for r in rows) / n
    gated = sum(r["gated_recall@0.5"] * r["frames"] for r in rows) / n
    for r in rows:
        print(r)
    print(f"frame-weighted recall@0.5: full {full:.3f}, gated {gated:.3f} over {n} frames")
    assert full >= 0.75 and gated >= 0.78
    # no clip where the proposals miss the target most of the time in both modes
    assert all(max(r["full_recall@0.5"], r["gated_recall@0.5"]) >= 0.3 for r in rows)
    # gating keeps the hit while cutting the candidates by an order of magnitude
    assert np.mean([r["gated_proposals_mean"] for r in rows]) < 0.3 * np.mean([r["full_proposals_mean"] for r in rows])
