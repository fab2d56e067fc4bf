"""report.json of a simulated flight: pure functions of the three logs.

Inputs: the mock PX4 log (modes, setpoints: :mod:`companion.sim.px4.mavlink_peer`), the peer's ground truth
(:mod:`companion.sim.drivers.peer`) and the app-side records of the runner (:class:`FlightRecord`).
The flight window is [first OFFBOARD engagement, stop]: ``duration_s`` counts from there and every
fraction below is over that window (``time_to_offboard_s`` says how long start-up took).
"""

from __future__ import annotations

import json
import math
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


# Fields that measure the host, not the flight: everything else in a lockstep report is the same for
# the same profile, scenario, seed and latency model (tests/test_sim_lockstep.py).
WALL_FIELDS = ("wall_time_s", "real_time_factor", "git_commit", "render_ms_mean", "perception_ms_mean", "cpu_s",
               "simulated_s_per_cpu_s", "host_load_1min")


def comparable(rep: dict) -> dict:
    """The report without its wall-clock and commit fields."""
    return {k: v for k, v in rep.items() if k not in WALL_FIELDS}


@dataclass
class FlightRecord:
    """What the driver's observer saw in the app (times: the app's clock -- monotonic in real time,
    simulated seconds in lockstep)."""

    processed: list = field(default_factory=list)  # (t_s, seq, truth_box or None, n_detections)
    estimates: list = field(default_factory=list)  # (t_s, state, box (4,), frame_seq)
    commands: list = field(default_factory=list)  # (sent_t_s, thrust_01, roll, pitch, yaw)
    states: list = field(default_factory=list)  # (t_s, old, new, reason)
    # the visual controller's rate / latency-aware bounds per command (control/timing.py):
    # (t_s, measured rate Hz, measured latency s, scale, push bound m/s^2, closing-speed bound m/s)
    bounds: list = field(default_factory=list)
    prompt_t_s: float | None = None
    engaged_t_s: float | None = None
    end_t_s: float | None = None
    frames_dropped: int = 0


def read_jsonl(path) -> list[dict]:
    out = []
    p = Path(path)
    if not p.exists():
        return out
    for line in p.read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass  # a line cut by a kill
    return out


def iou(a, b) -> float:
    ax, ay, aw, ah = a
    bx, by, bw, bh = b
    ix = max(0.0, min(ax + aw, bx + bw) - max(ax, bx))
    iy = max(0.0, min(ay + ah, by + bh) - max(ay, by))
    inter = ix * iy
    u = aw * ah + bw * bh - inter
    return float(inter / u) if u > 0 else 0.0


def git_commit(repo: Path | None = None) -> str:
    repo = repo or Path(__file__).resolve().parents[2]
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=repo, capture_output=True, text=True, timeout=5)
        sha = r.stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=repo,
                               capture_output=True, text=True, timeout=5).stdout.strip()
        return (sha + ("-dirty" if dirty else "")) if sha else "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def offboard_fraction(modes: list[dict], start_mode: str, t0: float, t1: float) -> float:
    """Share of [t0, t1] spent in OFFBOARD, from the mock's mode transitions."""
    if t1 <= t0:
        return 0.0
    mode, t_prev, on = start_mode, t0, 0.0
    for m in sorted(modes, key=lambda r: r["t_s"]):
        t = m["t_s"]
        if t <= t0:
            mode = m["to"]
            continue
        if t >= t1:
            break
        if mode == "OFFBOARD":
            on += t - t_prev
        mode, t_prev = m["to"], t
    if mode == "OFFBOARD":
        on += t1 - t_prev
    return on / (t1 - t0)


FALSE_TRACKING_IOU = 0.1  # a TRACKING box with less overlap than this with the true box follows something else
REAPPEAR_GAP_S = 0.1  # the target out of sight (no true box) at least this long, then back: an occlusion


def false_tracking_fraction(rec: FlightRecord, est_by_seq: dict, inwin) -> float:
    """Share of the flight's processed frames where the app reported TRACKING while its box's IoU
    with the true box was < 0.1 (no true box -- hidden, out of view -- counts as IoU 0)."""
    n = bad = 0
    for (t, seq, tb, _n) in rec.processed:
        if not inwin(t):
            continue
        n += 1
        e = est_by_seq.get(seq)
        if e is not None and e[1] == "tracking" and (tb is None or iou(e[2], tb) < FALSE_TRACKING_IOU):
            bad += 1
    return bad / n if n else 0.0


def reacquisitions(wframes: list[dict], rec: FlightRecord, est_by_seq: dict, t1: float) -> list[dict]:
    """Every reappearance of the target in the flight window (its true box back after at least
    REAPPEAR_GAP_S without one) and how long after it the app was TRACKING on it (a processed frame
    with state tracking and IoU >= 0.1 with the true box): ``{"t_s", "after_s"}``, ``after_s`` None
    when that never happened before the window's end ``t1``."""
    events, t_gone, seen = [], None, False
    for r in wframes:
        if r["truth"] is None:
            if seen and t_gone is None:
                t_gone = r["t_s"]
            continue
        if t_gone is not None and r["t_s"] - t_gone >= REAPPEAR_GAP_S:
            events.append(r["t_s"])
        t_gone, seen = None, True
    out = []
    for te in events:
        after = None
        for (t, seq, tb, _n) in rec.processed:
            if t < te or t > t1 or tb is None:
                continue
            e = est_by_seq.get(seq)
            if e is not None and e[1] == "tracking" and iou(e[2], tb) >= FALSE_TRACKING_IOU:
                after = t - te
                break
        out.append({"t_s": round(float(te), 3), "after_s": None if after is None else round(float(after), 3)})
    return out


def controller_bounds(rec: FlightRecord, inwin) -> dict | None:
    """What the controller measured of perception and the bounds it set from it, over the flight
    (medians, and the tightest scale): None when the visual controller never flew."""
    rows = [b for b in rec.bounds if inwin(b[0])]
    if not rows:
        return None

    def med(i):
        v = [float(r[i]) for r in rows if r[i] is not None and math.isfinite(r[i])]
        return round(float(np.median(v)), 4) if v else None

    sc = [float(r[3]) for r in rows]
    return {"perception_rate_hz_median": med(1), "perception_latency_s_median": med(2), "scale_median": med(3),
            "scale_min": round(min(sc), 4), "push_bound_mps2_median": med(4),
            "closing_speed_bound_mps_median": med(5)}


def build_report(*, scenario: str, profile: str, seed: int, px4_log, truth_log, rec: FlightRecord,
                 camera_wh: tuple[int, int], principal_px: tuple[float, float], perception: str,
                 wall_time_s: float, app_end_state: str, extra: dict | None = None) -> dict:
    px4 = read_jsonl(px4_log)
    truth = read_jsonl(truth_log)
    t0 = rec.engaged_t_s
    t1 = rec.end_t_s or (truth[-1]["t_s"] if truth else 0.0)
    engaged = t0 is not None
    if not engaged:
        t0 = rec.prompt_t_s or (truth[0]["t_s"] if truth else 0.0)
    inwin = (lambda t: t0 <= t <= t1)
    frames = [r for r in truth if r.get("kind") == "frame"]
    wframes = [r for r in frames if inwin(r["t_s"])]
    rep = {"scenario": scenario, "profile": profile, "seed": int(seed), "perception": perception,
           "duration_s": round(float(t1 - t0), 3) if engaged else 0.0, "engaged": engaged}
    autopilot, px4_mode = _autopilot_rows(px4, rec, t0, t1, engaged, inwin)
    rep.update(autopilot)
    rep.update(_tracking_rows(rec, wframes, principal_px, inwin, t0, t1))
    rep.update(_motion_rows(truth, inwin))
    rep["end_state"] = {"app": app_end_state, "px4_mode": px4_mode}
    rep.update(_frame_rows(truth, frames, wframes, rec, t0, t1, engaged))
    rep["camera_wh_px"] = list(camera_wh)
    rep["wall_time_s"] = round(float(wall_time_s), 2)
    rep["git_commit"] = git_commit()
    if extra:
        rep.update(extra)
    return rep


def _autopilot_rows(px4: list[dict], rec: FlightRecord, t0: float, t1: float, engaged: bool,
                    inwin) -> tuple[dict, str]:
    """What the mock PX4 saw: the time to OFFBOARD, its share of the window, the setpoint stream;
    and its last mode."""
    modes = [r for r in px4 if r.get("kind") == "mode"]
    start = next((r for r in px4 if r.get("kind") == "start"), {"mode": "POSCTL"})
    sps = np.array([r["t_s"] for r in px4 if r.get("kind") == "setpoint" and inwin(r["t_s"])])
    gaps = np.diff(sps) if len(sps) > 1 else np.array([])
    last_mode = modes[-1]["to"] if modes else start.get("mode", "?")
    return {
        "time_to_offboard_s": round(float(t0 - rec.prompt_t_s), 3) if engaged and rec.prompt_t_s else None,
        "offboard_time_fraction": round(offboard_fraction(modes, start.get("mode", "POSCTL"), t0, t1), 4) if engaged else 0.0,
        "setpoint_rate_hz_median": round(float(1.0 / np.median(gaps)), 2) if len(gaps) and np.median(gaps) > 0 else 0.0,
        "setpoint_gap_ms_max": round(float(gaps.max() * 1000.0), 2) if len(gaps) else None,
    }, last_mode


def _tracking_rows(rec: FlightRecord, wframes: list[dict], principal_px, inwin, t0: float, t1: float) -> dict:
    """The tracker against the true box: in view, tracked, IoU, false tracking, re-acquisitions."""
    in_view = [r["truth"] is not None for r in wframes]
    cx, cy = principal_px
    err = [math.hypot(r["truth"][0] + r["truth"][2] / 2 - cx, r["truth"][1] + r["truth"][3] / 2 - cy)
           for r in wframes if r["truth"] is not None]
    # tracked boxes: the estimate that followed each processed frame
    est_by_seq: dict[int, tuple] = {}
    for e in rec.estimates:
        est_by_seq.setdefault(e[3], e)
    ious, tracked = [], []
    for (t, seq, tb, _n) in rec.processed:
        if tb is None or not inwin(t):
            continue
        e = est_by_seq.get(seq)
        v = iou(e[2], tb) if e is not None and e[1] in ("tracking", "coasting") else 0.0
        ious.append(v)
        tracked.append(v > 0.0)
    reacq = reacquisitions(wframes, rec, est_by_seq, t1)
    # the worst one; a reappearance never re-acquired counts until the end of the flight
    reacq_s = max(((e["after_s"] if e["after_s"] is not None else t1 - e["t_s"]) for e in reacq), default=None)
    return {
        "target_in_view_fraction": round(float(np.mean(in_view)), 4) if in_view else 0.0,
        "tracked_fraction": round(float(np.mean(tracked)), 4) if tracked else 0.0,
        "mean_iou": round(float(np.mean(ious)), 4) if ious else 0.0,
        "false_tracking_fraction": round(false_tracking_fraction(rec, est_by_seq, inwin), 4),
        "reacquired_after_s": None if reacq_s is None else round(float(reacq_s), 3),
        "reacquisitions": [{"t_s": round(e["t_s"] - t0, 3), "after_s": e["after_s"]} for e in reacq],
        "controller_bounds": controller_bounds(rec, inwin),
        "image_error_px_median": round(float(np.median(err)), 2) if err else None,
    }


def _motion_rows(truth: list[dict], inwin) -> dict:
    """The vehicle against the target in the world: distances, speeds, collisions, the end."""
    states = [r for r in truth if r.get("kind") == "truth" and inwin(r["t_s"])]
    pos = np.array([r["pos"] for r in states]) if states else np.zeros((0, 3))
    tgt = np.array([r["target_pos"] for r in states]) if states else np.zeros((0, 3))
    dist = np.linalg.norm(pos - tgt, axis=1) if len(pos) else np.array([math.nan])
    vel = np.array([r["vel"] for r in states]) if states else np.zeros((1, 3))
    crashed = any(r["crashed"] for r in truth if r.get("kind") == "truth")
    hits = sorted({r["collision"] for r in truth if r.get("kind") == "truth" and r.get("collision")})
    return {
        "distance_m_initial": round(float(dist[0]), 3) if len(dist) else None,
        "distance_m_final": round(float(dist[-1]), 3) if len(dist) else None,
        "distance_m_min": round(float(np.nanmin(dist)), 3) if len(dist) else None,
        "speed_mps_max": round(float(np.linalg.norm(vel, axis=1).max()), 3),
        "target_speed_mps_max": round(max((r["target_speed"] for r in states), default=0.0), 3),
        "collided": bool(crashed or hits), "collisions": hits, "crashed": bool(crashed),
    }


def _frame_rows(truth: list[dict], frames: list[dict], wframes: list[dict], rec: FlightRecord, t0: float,
                t1: float, engaged: bool) -> dict:
    """The camera and the app's intake: frames rendered, processed, dropped, the renderer's stats."""
    stats = [r for r in truth if r.get("kind") == "render_stats"]
    return {
        "frames_rendered": len(frames), "frames_rendered_in_flight": len(wframes),
        "camera_fps_achieved": round(len(wframes) / (t1 - t0), 2) if engaged and t1 > t0 else None,
        "frames_processed": len(rec.processed), "frames_dropped": int(rec.frames_dropped),
        "render_ms_mean": stats[-1]["render_ms_mean"] if stats else None,
        "render_late_ticks": stats[-1]["late"] if stats else None,
        "render_mode": stats[-1].get("mode") if stats else None,
        "frames_not_rendered": stats[-1].get("not_rendered") if stats else None,  # demand mode: ticks skipped
    }


def series(truth_log, rec: FlightRecord, principal_px) -> dict:
    """Time series for the plots (t relative to the engagement, or the first sample)."""
    truth = read_jsonl(truth_log)
    st = [r for r in truth if r.get("kind") == "truth"]
    fr = [r for r in truth if r.get("kind") == "frame"]
    t0 = rec.engaged_t_s or (st[0]["t_s"] if st else 0.0)
    cx, cy = principal_px
    return {
        "t": np.array([r["t_s"] - t0 for r in st]),
        "pos": np.array([r["pos"] for r in st]).reshape(-1, 3),
        "target": np.array([r["target_pos"] for r in st]).reshape(-1, 3),
        "mode": [r["mode"] for r in st],
        "tf": np.array([r["t_s"] - t0 for r in fr if r["truth"] is not None]),
        "ex": np.array([r["truth"][0] + r["truth"][2] / 2 - cx for r in fr if r["truth"] is not None]),
        "ey": np.array([r["truth"][1] + r["truth"][3] / 2 - cy for r in fr if r["truth"] is not None]),
        "tc": np.array([c[0] - t0 for c in rec.commands]),
        "cmd": np.array([c[1:] for c in rec.commands]).reshape(-1, 4),
    }
