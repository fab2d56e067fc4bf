"""systemd/companion@.service: hardened template unit; `systemd-analyze verify` passes."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[1] / "systemd" / "companion@.service"


def _service() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    section = None
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        k, _, v = line.partition("=")
        out.setdefault(f"{section}.{k}", []).append(v)
    return out


def test_unit_runs_the_profile_and_is_hardened():
    s = _service()
    assert s["Service.ExecStart"][0].endswith("companion run --profile %i")
    assert s["Service.KillSignal"] == ["SIGTERM"] and s["Service.Restart"] == ["on-failure"]
    assert s["Service.StandardOutput"] == ["journal"] and s["Service.StandardError"] == ["journal"]
    assert s["Service.User"] == ["companion"] and s["Service.NoNewPrivileges"] == ["yes"]
    assert s["Service.ProtectSystem"] == ["strict"] and s["Service.DevicePolicy"] == ["closed"]
    devs = s["Service.DeviceAllow"]
    assert devs and all(d.split()[0] in {"char-video4linux", "char-ttyACM", "char-ttyUSB", "char-ttyS", "char-ttyTHS"}
                        for d in devs)
    assert s["Service.CapabilityBoundingSet"] == [""]
    assert float(s["Service.TimeoutStopSec"][0]) >= 2.0  # the app needs < 2 s to hand back
    # READY=1 / STATUS= / WATCHDOG=1 / STOPPING=1 from the main process (tests/test_sd_notify.py)
    assert s["Service.Type"] == ["notify"] and s["Service.NotifyAccess"] == ["main"]
    assert 1.0 <= float(s["Service.WatchdogSec"][0]) <= 10.0
    assert s["Install.WantedBy"] == ["multi-user.target"]


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed (apt-get install systemd)")
def test_systemd_analyze_verify(tmp_path):
    exe = shutil.which("companion") or str(Path(sys.executable).parent / "companion")
    assert Path(exe).exists(), "the companion console script must be installed (pip install -e .)"
    unit = tmp_path / "companion@.service"
    unit.write_text(UNIT.read_text().replace("/opt/companion/venv/bin/companion", exe))
    r = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "companion@indoor.service")],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    out = r.stdout + r.stderr
    assert r.returncode == 0, out
    for bad in ("Unknown key", "Unknown section", "Invalid", "Failed to parse", "not executable"):
        assert bad not in out, out
