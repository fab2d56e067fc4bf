"""`companion run` start-up errors: a clear one-line message and exit 2, never a traceback."""

from __future__ import annotations

import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from px4mock import REPO, free_udp_port


def run(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run([sys.executable, "-m", "companion", "run", "--no-operator", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=timeout)


@pytest.mark.parametrize("args,words", [
    (("--profile", "no_such_profile"), "profile file not found"),
    (("--camera", "/no/such/video.mp4"), "camera '/no/such/video.mp4'"),
    (("--camera", "none", "--prompt", "12"), "expected X,Y"),
    (("--camera", "none", "--connect", "http://x"), "--connect"),
    (("--camera", "sim"), "sim://HOST:PORT"),
])
def test_startup_errors_exit_2(args, words):
    r = run(*args)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_no_autopilot_exit_2(tmp_path):
    prof = tmp_path / "p.toml"
    prof.write_text('extends = "indoor"\n[link]\nautopilot_timeout_s = 0.5\n')
    r = run("--profile", str(prof), "--camera", "none", "--connect", f"udpin://127.0.0.1:{free_udp_port()}")
    assert r.returncode == 2 and "no autopilot heartbeat" in r.stderr and "Traceback" not in r.stderr, r.stderr


@pytest.mark.parametrize("section,words", [
    ('[perception]\nbackend = "fastsam"\nweights_path = "missing.pt"\n', "perception"),
    # nanotrack extends indoor and resets its CSRT-only settings (a profile switching an indoor
    # profile to nanotrack is refused for those, by name: test_config)
    ('extends = "nanotrack"\n[tracker]\ntemplate_weights_dir = "no/such/dir"\n', "nanotrack weights folder"),
])
def test_bad_weights_exit_2(tmp_path, section, words):
    (tmp_path / "img").mkdir()
    cv2.imwrite(str(tmp_path / "img" / "0.png"), np.zeros((544, 960, 3), np.uint8))
    prof = tmp_path / "p.toml"
    prof.write_text(section if section.startswith("extends") else 'extends = "indoor"\n' + section)
    r = run("--profile", str(prof), "--camera", str(tmp_path / "img"))
    assert r.returncode == 2 and words in r.stderr and "Traceback" not in r.stderr, r.stderr


def test_operator_start_imports_nothing_after_start_up(tmp_path):
    """A stop after ``build_app`` counts against the app's 2 s budget; one during start-up ends the
    process at once.  So everything the live view and the recorder start with is imported during
    start-up: attaching and starting the operator afterwards imports no module (the recording tap
    once pulled in the tracker -- filterpy, scipy -- and a 3 s import at a load of 10 overran the
    budget, tests/test_stop_stress.py)."""
    code = f"""
import asyncio, sys
from companion.commands.run import _import_operator
from companion.config import load_profile
from companion.pipeline import build_app
attach = _import_operator()
prof = load_profile("indoor").with_overrides({{"prompt.port": 0}})
app = build_app(prof, camera=None, handle_signals=False)
before = set(sys.modules)
op = attach(app, prof, record_dir={str(tmp_path / "rec")!r})
async def serve():
    async with op:
        pass
asyncio.run(serve())
print(sorted(set(sys.modules) - before))
"""
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]", r.stdout
