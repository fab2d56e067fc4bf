"""`companion replay`'s scores and files: ``companion.eval``'s metrics of a replay against the live
boxes (and the simulator's truth), and the files `companion eval` writes, for one recording seen as
one sequence (companion/eval/replay.py replays; this scores what it returns)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def score(result: dict[str, Any]) -> dict[str, Any]:
    """`companion eval`'s metrics of the replay vs the live boxes (and vs truth when recorded)."""
    from companion.eval.metrics import iou_pairwise, sequence_metrics

    rows = result["rows"]
    out: dict[str, Any] = {k: v for k, v in result.items() if k != "rows"}
    if not rows:
        return out
    rp = np.array([r["replay_box"] for r in rows], float)
    lv = np.array([r["live_box"] for r in rows], float)
    tr = np.array([r["truth"] for r in rows], float)
    rfail = ~np.all(np.isfinite(rp), axis=1)
    lfail = ~np.all(np.isfinite(lv), axis=1)
    out["replay_vs_live"] = sequence_metrics(rp, lv, rfail, track_s=result.get("perception_s", 0.0))
    both = ~rfail & ~lfail
    iou = iou_pairwise(np.nan_to_num(rp), np.nan_to_num(lv))
    out["agreement"] = {
        "frames": len(rows),
        "state_agreement": float(np.mean([r["replay_state"] == r["live_state"] for r in rows])),
        "both_have_box": int(both.sum()),
        "mean_iou_where_both": float(iou[both].mean()) if both.any() else None,
        "min_iou_where_both": float(iou[both].min()) if both.any() else None,
        "max_abs_px_where_both": float(np.abs(rp[both] - lv[both]).max()) if both.any() else None,
    }
    if np.any(np.all(np.isfinite(tr), axis=1)):
        out["replay_vs_truth"] = sequence_metrics(rp, tr, rfail)
        out["live_vs_truth"] = sequence_metrics(lv, tr, lfail)
    return out


def _eval_boxes(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """NaN rows (no box) -> `companion eval`'s convention: failed, box = last position, size 0."""
    out = np.zeros_like(boxes)
    failed = ~np.all(np.isfinite(boxes), axis=1)
    last = np.zeros(4)
    for i, b in enumerate(boxes):
        if failed[i]:
            out[i] = [last[0], last[1], 0.0, 0.0]
        else:
            out[i] = last = b
    return out, failed


def write_eval_outputs(out_dir: Path, name: str, rows: list[dict], ref: np.ndarray,
                       trackers: dict[str, np.ndarray], notes: list[str], render: bool) -> dict:
    """The files `companion eval` writes (metrics.json, summary.md, success.png, precision.png,
    render/NAME.mp4), with ``ref`` as the annotation, for one recording seen as one sequence."""
    from companion.eval.datasets import Sequence
    from companion.eval.metrics import sequence_metrics
    from companion.eval.plots import precision_plot, success_plot
    from companion.eval.runner import summarise
    from companion.eval.summary import write_summary

    out_dir.mkdir(parents=True, exist_ok=True)
    per: dict[str, dict] = {}
    for tname, boxes in trackers.items():
        b, failed = _eval_boxes(np.asarray(boxes, float))
        m = sequence_metrics(b, ref, failed)
        m["boxes"], m["failed"] = b.tolist(), failed.astype(int).tolist()
        per[tname] = m
    summary = summarise({name: per})
    summary["notes"] = notes
    (out_dir / "metrics.json").write_text(json.dumps(summary, indent=1))
    write_summary(out_dir / "summary.md", summary, notes)
    success_plot(summary["mean"], out_dir / "success.png")
    precision_plot(summary["mean"], out_dir / "precision.png")
    if render and rows:
        from companion.eval.render import render_sequence

        ts = np.array([r["t"] for r in rows], float)
        dt = float(np.median(np.diff(ts))) if len(ts) > 1 else 0.0
        fps = 1.0 / dt if dt > 1e-3 else 15.0
        seq = Sequence(name, [Path(r["image"]) for r in rows], np.asarray(ref, float), fps)
        (out_dir / "render").mkdir(exist_ok=True)
        render_sequence(seq, per, out_dir / "render" / f"{name}.mp4", fps=fps)
    return summary
