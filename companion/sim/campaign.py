"""A flight campaign's arithmetic: which flights, and what they add up to (pure functions).

``companion campaign`` (:mod:`companion.commands.campaign`) flies every scenario x seed through
:func:`companion.sim.drivers.fly.fly` and hands the reports here:

* :func:`parse_seeds` / :func:`parse_scenarios`: the command line's lists (``0-9``, ``0,3,5-7``);
* :func:`run_entry`: one element of ``campaign.json``'s ``runs``;
* :func:`summarize`: ``summary`` per scenario (the issue's fields, over the flights that ran; a
  flight that raised counts in ``flights`` and ``failed`` and in no metric);
* :func:`summary_markdown`: ``summary.md`` (the scenario table, then one row per flight).
"""

from __future__ import annotations

import statistics

SUMMARY_FIELDS = ("flights", "tracked_fraction_min", "tracked_fraction_median", "mean_iou_median",
                  "target_in_view_fraction_min", "false_tracking_max", "collisions", "distance_m_final_median")


def parse_seeds(text: str) -> list[int]:
    """``"0-9"`` -> [0..9]; ``"0,3,5-7"`` -> [0, 3, 5, 6, 7]; duplicates dropped, order kept.
    Raises ValueError with the reason."""
    out: list[int] = []
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            raise ValueError(f"seeds {text!r}: empty item")
        lo, sep, hi = part.partition("-")
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f"seeds {text!r}: {part!r} is not N or N-M (non-negative integers)") from None
        if a < 0 or b < a:
            raise ValueError(f"seeds {text!r}: {part!r} must be N-M with 0 <= N <= M")
        out.extend(s for s in range(a, b + 1) if s not in out)
    return out


def parse_scenarios(text: str, known) -> list[str]:
    """``"park-run,corridor"`` -> the list, each one of ``known``.  Raises ValueError."""
    names = [s.strip() for s in str(text).split(",") if s.strip()]
    if not names:
        raise ValueError("scenarios: none given")
    bad = [s for s in names if s not in known]
    if bad:
        raise ValueError(f"scenarios: unknown {', '.join(bad)} (known: {', '.join(known)})")
    return list(dict.fromkeys(names))


def flight_dir_name(scenario: str, seed: int) -> str:
    return f"{scenario}-seed{seed}"


def run_entry(scenario: str, seed: int, profile: str, clock: str, perception: str, report: dict | None,
              error: str | None = None) -> dict:
    """One element of ``runs``; a flight that raised has ``report = {}`` and ``error``."""
    e = {"scenario": scenario, "seed": int(seed), "profile": profile, "clock": clock, "perception": perception,
         "report": report if report is not None else {}}
    if error is not None:
        e["error"] = error
    return e


def _vals(reports: list[dict], key: str) -> list[float]:
    return [float(r[key]) for r in reports if r.get(key) is not None]


def _r(x: float | None) -> float | None:
    return None if x is None else round(float(x), 4)


def summarize(runs: list[dict]) -> dict:
    """``summary``: {scenario: {flights, tracked_fraction_min, ...}} in the order scenarios first appear."""
    by: dict[str, list[dict]] = {}
    for run in runs:
        by.setdefault(run["scenario"], []).append(run)
    out = {}
    for sc, rs in by.items():
        reps = [r["report"] for r in rs if r.get("report") and "error" not in r]
        tf, iou = _vals(reps, "tracked_fraction"), _vals(reps, "mean_iou")
        inv, ft = _vals(reps, "target_in_view_fraction"), _vals(reps, "false_tracking_fraction")
        dfin = _vals(reps, "distance_m_final")
        out[sc] = {
            "flights": len(rs),
            "tracked_fraction_min": _r(min(tf)) if tf else None,
            "tracked_fraction_median": _r(statistics.median(tf)) if tf else None,
            "mean_iou_median": _r(statistics.median(iou)) if iou else None,
            "target_in_view_fraction_min": _r(min(inv)) if inv else None,
            "false_tracking_max": _r(max(ft)) if ft else None,
            "collisions": sum(1 for r in reps if r.get("collided")),
            "distance_m_final_median": _r(statistics.median(dfin)) if dfin else None,
        }
        failed = len(rs) - len(reps)
        if failed:
            out[sc]["failed"] = failed
    return out


def _cell(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.2f}" if abs(v) >= 10 else f"{v:.3f}"
    return str(v)


_COLUMNS = (("flights", "flights"), ("target_in_view_fraction_min", "in view min"),
            ("tracked_fraction_min", "tracked min"), ("tracked_fraction_median", "tracked median"),
            ("mean_iou_median", "IoU median"), ("false_tracking_max", "false tracking max"),
            ("collisions", "collisions"), ("distance_m_final_median", "final distance median (m)"))
_RUN_COLUMNS = (("target_in_view_fraction", "in view"), ("tracked_fraction", "tracked"), ("mean_iou", "IoU"),
                ("false_tracking_fraction", "false tracking"), ("reacquired_after_s", "reacquired after (s)"),
                ("distance_m_final", "final distance (m)"), ("collided", "collided"),
                ("offboard_time_fraction", "offboard"), ("perception_rate_hz", "perception Hz"),
                ("controller_bounds.scale_median", "bound scale"))


def _get(rep: dict, dotted: str):
    v = rep
    for k in dotted.split("."):
        v = v.get(k) if isinstance(v, dict) else None
    return v


def summary_table(summary: dict) -> str:
    """The scenario table (markdown)."""
    head = "| scenario | " + " | ".join(t for _k, t in _COLUMNS) + " |"
    rule = "|---" * (len(_COLUMNS) + 1) + "|"
    rows = []
    for sc, s in summary.items():
        fl = f"{s['flights']} ({s['failed']} failed)" if s.get("failed") else str(s["flights"])
        cells = [fl] + [_cell(s.get(k)) for k, _t in _COLUMNS[1:]]
        rows.append(f"| {sc} | " + " | ".join(cells) + " |")
    return "\n".join([head, rule, *rows])


def summary_markdown(summary: dict, runs: list[dict], header: dict) -> str:
    """summary.md: what was flown (``header``: command, clock, perception, ...), the scenario table,
    one row per flight, and the errors of the flights that raised."""
    lines = ["# Flight campaign", ""]
    lines += [f"- {k}: `{v}`" for k, v in header.items()]
    lines += ["", summary_table(summary), "", "## Flights", ""]
    lines.append("| scenario | seed | " + " | ".join(t for _k, t in _RUN_COLUMNS) + " | end |")
    lines.append("|---" * (len(_RUN_COLUMNS) + 3) + "|")
    for run in runs:
        rep = run.get("report") or {}
        if "error" in run:
            lines.append(f"| {run['scenario']} | {run['seed']} | " + " | ".join("-" for _ in _RUN_COLUMNS)
                         + f" | error: {run['error'].splitlines()[0][:120] if run['error'] else '?'} |")
            continue
        end = rep.get("end_state") or {}
        end_s = f"{end.get('app', '?')} / {end.get('px4_mode', '?')}" if isinstance(end, dict) else str(end)
        lines.append(f"| {run['scenario']} | {run['seed']} | " + " | ".join(_cell(_get(rep, k)) for k, _t in _RUN_COLUMNS)
                     + f" | {end_s.replace('|', '/')} |")
    return "\n".join(lines) + "\n"


__all__ = ["SUMMARY_FIELDS", "parse_seeds", "parse_scenarios", "flight_dir_name", "run_entry", "summarize",
           "summary_table", "summary_markdown"]
