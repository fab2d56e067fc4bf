"""The summary.md of a tracker evaluation (``companion eval``, ``companion replay``): the mean over
sequences per tracker, success AUC / P@20 per sequence, and the ablation table."""

from __future__ import annotations

from pathlib import Path


def _fmt(v):
    return f"{v:.3f}" if isinstance(v, float) else ("-" if v is None else str(v))


def write_summary(path: Path, summary: dict, notes: list[str]) -> None:
    mean = summary["mean"]
    seqs = summary["sequences"]
    cols = ("success_auc", "precision_20px", "mean_iou", "overlap", "tracked", "false_tracking", "lost_recall", "fps")
    lines = ["# companion eval", "", *[f"- {n}" for n in notes], "", "## Mean over sequences", "",
             "| tracker | " + " | ".join(cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for t, m in sorted(mean.items(), key=lambda kv: -kv[1]["success_auc"]):
        lines.append(f"| {t} | " + " | ".join(_fmt(m.get(c)) for c in cols) + " |")
    trackers = list(mean)
    lines += ["", "## Success AUC / P@20 per sequence", "", "| sequence | " + " | ".join(trackers) + " |",
              "|---" * (len(trackers) + 1) + "|"]
    for s, per in seqs.items():
        cells = [f"{per[t]['success_auc']:.3f} / {per[t]['precision_20px']:.3f}" if t in per else "-" for t in trackers]
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    abl = [t for t in trackers if t.startswith("companion(")]
    if abl:
        lines += ["", "## Ablation (Table II style: Tracked % / success AUC, mean over sequences)", "",
                  "| (λ_IOU, λ_EKF, λ_MAP) | template | learned | colour | Tracked % | Overlap % | AUC | P@20 | "
                  "false_tracking | lost_recall |", "|---|---|---|---|---|---|---|---|---|---|"]
        rows = ("companion-template", "companion-learned", "companion-colour", "companion", "companion-click",
                "companion+cap")
        for t in abl + [x for x in rows if x in mean]:
            m = mean[t]
            tmpl = "off" if t.startswith("companion(") or t == "companion-template" else "on (profile)"
            lrn = "off" if t.startswith("companion(") or t == "companion-learned" else "on (profile)"
            col = "off" if t.startswith("companion(") or t == "companion-colour" else "on (profile)"
            lines.append(f"| {t} | {tmpl} | {lrn} | {col} | {100 * m['tracked']:.0f} | {100 * m['overlap']:.0f} | "
                         f"{m['success_auc']:.3f} | {m['precision_20px']:.3f} | {_fmt(m.get('false_tracking'))} | "
                         f"{_fmt(m.get('lost_recall'))} |")
    path.write_text("\n".join(lines) + "\n")
