"""flight.png of a simulated flight: top view of the drone and target paths, distance, image error
and the commanded thrust / attitude over time; a campaign's plot per scenario (matplotlib, Agg
backend, no display needed)."""

from __future__ import annotations

import math

import numpy as np


def flight_png(path, s: dict, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(12, 8))
    a = ax[0, 0]
    if len(s["pos"]):
        a.plot(s["pos"][:, 1], s["pos"][:, 0], "b-", label="drone")
        a.plot(s["target"][:, 1], s["target"][:, 0], "r-", label="target")
        a.plot(s["pos"][0, 1], s["pos"][0, 0], "bo")
        a.plot(s["target"][0, 1], s["target"][0, 0], "ro")
    a.set_xlabel("east (m)")
    a.set_ylabel("north (m)")
    a.set_title("top view")
    a.axis("equal")
    a.legend()
    a = ax[0, 1]
    if len(s["pos"]):
        d = np.linalg.norm(s["pos"] - s["target"], axis=1)
        a.plot(s["t"], d, "k-", label="distance (m)")
        a.plot(s["t"], -s["pos"][:, 2], "b--", label="drone altitude (m)")
    a.axvline(0.0, color="g", lw=0.8)
    a.set_xlabel("t since OFFBOARD (s)")
    a.legend()
    a.set_title("distance to the target")
    a = ax[1, 0]
    if len(s["tf"]):
        a.plot(s["tf"], s["ex"], "r.", ms=2, label="e_u (px)")
        a.plot(s["tf"], s["ey"], "b.", ms=2, label="e_v (px)")
    a.axvline(0.0, color="g", lw=0.8)
    a.set_xlabel("t since OFFBOARD (s)")
    a.set_title("true target centre - principal point")
    a.legend()
    a = ax[1, 1]
    if len(s["tc"]):
        c = s["cmd"]
        a.plot(s["tc"], c[:, 0], "k-", label="thrust (0..1)")
        a2 = a.twinx()
        a2.plot(s["tc"], np.degrees(c[:, 1]), "r-", lw=0.8, label="roll sp (deg)")
        a2.plot(s["tc"], np.degrees(c[:, 2]), "b-", lw=0.8, label="pitch sp (deg)")
        a2.set_ylabel("deg")
        a2.legend(loc="upper right")
    a.set_xlabel("t since OFFBOARD (s)")
    a.set_title("commanded thrust / attitude")
    a.legend(loc="upper left")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def distance_series(truth_log) -> tuple[np.ndarray, np.ndarray]:
    """(t since the first OFFBOARD sample, drone-target distance in m) from a flight's truth.jsonl."""
    from companion.sim.report import read_jsonl

    st = [r for r in read_jsonl(truth_log) if r.get("kind") == "truth"]
    if not st:
        return np.zeros(0), np.zeros(0)
    t0 = next((r["t_s"] for r in st if r.get("mode") == "OFFBOARD"), st[0]["t_s"])
    t = np.array([r["t_s"] - t0 for r in st])
    d = np.linalg.norm(np.array([r["pos"] for r in st]) - np.array([r["target_pos"] for r in st]), axis=1)
    return t, d


def campaign_png(path, scenario: str, runs: list[dict], truth_logs: dict, title: str) -> None:
    """One scenario of a campaign: the per-seed metrics (bars) and every flight's distance to the
    target over time (``truth_logs``: seed -> truth.jsonl path; missing files are skipped)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(13, 4.8))
    a = ax[0]
    keys = (("target_in_view_fraction", "in view"), ("tracked_fraction", "tracked"), ("mean_iou", "mean IoU"),
            ("false_tracking_fraction", "false tracking"))
    seeds = [r["seed"] for r in runs]
    x = np.arange(len(runs))
    w = 0.8 / len(keys)
    for i, (k, label) in enumerate(keys):
        v = [float((r.get("report") or {}).get(k) or 0.0) for r in runs]
        a.bar(x + (i - (len(keys) - 1) / 2) * w, v, w, label=label)
    for j, r in enumerate(runs):
        rep = r.get("report") or {}
        if "error" in r or rep.get("collided"):
            a.text(j, 1.02, "error" if "error" in r else "hit", ha="center", color="r", fontsize=8)
    a.set_xticks(x, [str(s) for s in seeds])
    a.set_xlabel("seed")
    a.set_ylim(0, 1.1)
    a.set_title("per flight")
    a.legend(fontsize=8, loc="lower right")
    a = ax[1]
    for seed in seeds:
        t, d = distance_series(truth_logs.get(seed, ""))
        if len(t):
            a.plot(t, d, lw=1, label=f"seed {seed}")
    a.axvline(0.0, color="g", lw=0.8)
    a.set_xlabel("t since OFFBOARD (s)")
    a.set_ylabel("distance to the target (m)")
    a.set_title("distance")
    if seeds:
        a.legend(fontsize=7, ncol=2)
    fig.suptitle(f"{scenario}: {title}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def rpy(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
