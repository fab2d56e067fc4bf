"""A child process of the simulator dies with its parent.

A ``kill -9`` of ``companion sim`` must not leave its peer (mock PX4 + physics + renderer) spinning
at half a core: :func:`die_with_parent` asks Linux for a signal when the parent dies
(``prctl(PR_SET_PDEATHSIG)`` through ctypes) and, as a portable fallback and against the race of a
parent that died before the call, watches the parent pid from a daemon thread.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading

PR_SET_PDEATHSIG = 1


def _pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(sig), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def die_with_parent(parent_pid: int | None = None, sig: int = signal.SIGTERM, poll_s: float = 0.5) -> None:
    """Send ``sig`` to this process when ``parent_pid`` (default: the current parent) is gone."""
    ppid = os.getppid() if parent_pid is None else int(parent_pid)
    _pdeathsig(sig)

    def gone() -> bool:
        return os.getppid() != ppid

    if gone():  # it died before we asked
        os.kill(os.getpid(), sig)
        return

    def watch() -> None:
        ev = threading.Event()
        while not ev.wait(poll_s):
            if gone():
                os.kill(os.getpid(), sig)
                if not ev.wait(5.0):  # the handler did not end us: go
                    os._exit(3)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()
