"""Benchmark the offboard link: the real App + MAVSDK against the mock PX4 (another process, UDP).

Measures, over ``--duration`` seconds (default 60) in OFFBOARD with the HoverHold command source:
* setpoint rate and gap distribution, from what the MOCK received (its log);
* telemetry-to-command latency: (a) age of the newest attitude/rate sample when the command that
  used it was sent, (b) the mock's send time of the newest HIGHRES_IMU -> command send (one
  monotonic clock for both processes), (c) command send -> receipt at the mock;
* CPU of the app process (process_time / wall; this process runs only the App and its MAVSDK);
* start-up: ``python -m companion run --camera none --prompt X,Y`` spawned against a running mock:
  spawn -> first setpoint at the mock, spawn -> OFFBOARD, and SIGTERM -> exit.

Prints one JSON object.  Usage: ``python tools/bench_link.py [--duration 60] [--startup-runs 3] [--nice -10]``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import select
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]


def free_udp_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def start_mock(port: int, log: Path) -> tuple[subprocess.Popen, int]:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    p = subprocess.Popen([sys.executable, "-m", "companion.sim.px4", "--mavlink", f"udpout:127.0.0.1:{port}",
                          "--log", str(log)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env)
    r, _, _ = select.select([p.stdout], [], [], 20.0)
    line = p.stdout.readline() if r else ""
    if not line:
        p.kill()
        raise SystemExit("mock PX4 did not start")
    return p, json.loads(line)["control_port"]


def records(log: Path) -> list[dict]:
    out = []
    for line in log.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def pct(a, qs=(50, 90, 99, 99.9)) -> dict:
    a = np.asarray(a, float)
    d = {f"p{q:g}": round(float(np.percentile(a, q)), 3) for q in qs}
    d["max"] = round(float(a.max()), 3)
    d["mean"] = round(float(a.mean()), 3)
    return d


class Probe:
    """Observer: at each sent command, note the telemetry it was computed from."""

    def __init__(self, app):
        self.app = app
        self.on = False
        self.rows = []

    def on_command(self, cmd, sent_t_s):
        if not self.on:
            return
        link = self.app.link
        imu = link.imu()
        ap_t = link.imu_autopilot_t_s()
        self.rows.append((sent_t_s, imu.t_s if imu else np.nan, ap_t if ap_t is not None else np.nan))


async def steady(duration_s: float, tmp: Path) -> dict:
    from companion.app import App
    from companion.config import load_profile
    from companion.control.hover import HoverHold
    from companion.io.prompt import PointPrompt

    port = free_udp_port()
    prof = load_profile("indoor").with_overrides({"link.connect_url": f"udpin://127.0.0.1:{port}"})
    app = App(prof, command_source=HoverHold(prof.controller), handle_signals=False)
    probe = Probe(app)
    app.add_observer(probe)
    task = asyncio.ensure_future(app.run())
    await asyncio.sleep(0.2)
    log = tmp / "steady.jsonl"
    mock, _ = start_mock(port, log)
    try:
        while app.state.value != "WAITING_FOR_TARGET":
            await asyncio.sleep(0.02)
        app.inbox.put(PointPrompt(10, 10))
        while app.state.value != "OFFBOARD_TRACKING":
            await asyncio.sleep(0.02)
        await asyncio.sleep(0.5)
        probe.on = True
        c0, w0, n0 = time.process_time(), time.monotonic(), app.link.sent
        await asyncio.sleep(duration_s)
        c1, w1, n1 = time.process_time(), time.monotonic(), app.link.sent
        probe.on = False
        end_state, end_reason = app.state.value, app.last_reason
        counters = app.snapshot().counters
        app.request_stop("bench done")
        await task
    finally:
        mock.send_signal(signal.SIGTERM)
        mock.wait(5)
    recs = records(log)
    t = np.array([r["t_s"] for r in recs if r["kind"] == "setpoint" and w0 <= r["t_s"] <= w1])
    gaps_ms = np.diff(t) * 1e3
    rows = np.array(probe.rows)
    age_ms = (rows[:, 0] - rows[:, 1]) * 1e3
    e2e_ms = (rows[:, 0] - rows[:, 2]) * 1e3
    e2e_ms = e2e_ms[np.isfinite(e2e_ms)]
    # command -> receipt: match each send to the first receipt after it
    sends = rows[:, 0]
    idx = np.searchsorted(t, sends)
    ok = idx < len(t)
    transit_ms = (t[idx[ok]] - sends[ok]) * 1e3
    transit_ms = transit_ms[transit_ms < 10.0]
    return {
        "duration_s": round(w1 - w0, 2), "end_state": end_state, "end_reason": end_reason,
        "watchdog_trips": counters["watchdog_trips"],
        "setpoints_received": int(len(t)), "setpoints_sent": int(n1 - n0),
        "rate_hz_median": round(float(1e3 / np.median(gaps_ms)), 2),
        "rate_hz_mean": round(float((len(t) - 1) / (t[-1] - t[0])), 2),
        "gap_ms": pct(gaps_ms), "gaps_over_ms": {str(k): int((gaps_ms > k).sum()) for k in (12, 15, 20, 30, 50)},
        "telemetry_age_at_send_ms": pct(age_ms), "imu_sent_to_command_sent_ms": pct(e2e_ms),
        "command_sent_to_autopilot_ms": pct(transit_ms),
        "app_cpu_percent_of_one_core": round(100.0 * (c1 - c0) / (w1 - w0), 1),
        "loop_overruns": counters["overruns"], "loop_max_late_ms": round(counters["max_late_ms"], 1),
    }


def startup(runs: int, tmp: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    first, offb, stop = [], [], []
    for i in range(runs):
        port = free_udp_port()
        log = tmp / f"startup{i}.jsonl"
        mock, _ = start_mock(port, log)
        try:
            time.sleep(0.3)
            t0 = time.monotonic()
            app = subprocess.Popen([sys.executable, "-m", "companion", "run", "--profile", "indoor", "--connect",
                                    f"udpin://127.0.0.1:{port}", "--camera", "none", "--prompt", "10,10",
                                    "--no-operator"], cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                   stderr=subprocess.DEVNULL)
            t_first = t_off = None
            t_end = time.monotonic() + 30
            while time.monotonic() < t_end and t_off is None:
                time.sleep(0.02)
                for r in records(log):
                    if r["kind"] == "setpoint" and t_first is None:
                        t_first = r["t_s"]
                    if r["kind"] == "mode" and r["to"] == "OFFBOARD":
                        t_off = r["t_s"]
            ts = time.monotonic()
            app.send_signal(signal.SIGTERM)
            app.wait(10)
            stop.append(time.monotonic() - ts)
            first.append(None if t_first is None else t_first - t0)  # None: not within 30 s
            offb.append(None if t_off is None else t_off - t0)
        finally:
            mock.send_signal(signal.SIGTERM)
            mock.wait(5)
    r3 = lambda a: [None if x is None else round(x, 3) for x in a]  # noqa: E731
    return {"runs": runs, "spawn_to_first_setpoint_s": r3(first), "spawn_to_offboard_s": r3(offb),
            "sigterm_to_exit_s": r3(stop)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--startup-runs", type=int, default=3)
    ap.add_argument("--nice", type=int, default=None, help="run app + mock at this niceness (the unit uses -10)")
    args = ap.parse_args()
    if args.nice is not None:
        os.setpriority(os.PRIO_PROCESS, 0, args.nice)  # children (mock, companion run) inherit it
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        out = {"host": {"cpus": os.cpu_count(), "loadavg_1m_at_start": round(os.getloadavg()[0], 2),
                        "nice": os.getpriority(os.PRIO_PROCESS, 0)}}
        out["steady"] = asyncio.run(steady(args.duration, tmp))
        if args.startup_runs > 0:
            out["startup"] = startup(args.startup_runs, tmp)
        out["host"]["loadavg_1m_at_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
