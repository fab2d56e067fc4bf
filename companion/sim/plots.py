"""flight.png of a simulated flight: top view of the drone and target paths, distance, image error
and the commanded thrust / attitude over time (matplotlib, Agg backend, no display needed)."""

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


def rpy(q) -> tuple[float, float, float]:
    w, x, y, z = q
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return roll, pitch, yaw
