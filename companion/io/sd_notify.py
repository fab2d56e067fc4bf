"""systemd's service notification protocol (sd_notify(3)): datagrams to ``$NOTIFY_SOCKET``.

The whole protocol is newline-separated ``KEY=VALUE`` lines in one datagram on a Unix socket whose
path systemd passes in ``NOTIFY_SOCKET`` (a leading ``@`` is Linux's abstract namespace); the
watchdog interval comes in ``WATCHDOG_USEC`` (for the process ``WATCHDOG_PID``, when set).  That
is a dozen lines of socket code: no new dependency for it.

:class:`SdNotifier` is a no-op without ``NOTIFY_SOCKET`` (a shell, a test, another init) and never
raises nor blocks: a notification that cannot be sent is logged once and the flight goes on.
It is thread-safe (one ``sendto`` per message).  What to send and when is decided elsewhere
(:mod:`companion.app.service`); this module only carries it.
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger("companion.systemd")


class SdNotifier:
    def __init__(self, env: dict | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.address = ("\0" + addr[1:]) if addr.startswith("@") else addr
        self.watchdog_s = _watchdog_interval_s(env)
        self._sock: socket.socket | None = None
        self._warned = False
        if self.address:
            try:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                self._sock.setblocking(False)  # called from the control loop: never wait on systemd
            except OSError as e:
                self._fail(e)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *lines: str) -> bool:
        """Send ``KEY=VALUE`` lines as one datagram; False when off or it failed."""
        sock = self._sock
        if sock is None or not lines:
            return False
        msg = "\n".join(line.replace("\n", " ") for line in lines).encode("utf-8", "replace")
        try:
            sock.sendto(msg, self.address)
            return True
        except OSError as e:
            self._fail(e)
            return False

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _fail(self, e: OSError) -> None:
        if not self._warned:
            self._warned = True
            log.warning("systemd notification to %r failed: %s (further failures not logged)",
                        self.address.replace("\0", "@"), e)


def _watchdog_interval_s(env) -> float | None:
    """systemd's watchdog interval for THIS process (``WATCHDOG_USEC``), or None."""
    usec, pid = env.get("WATCHDOG_USEC", ""), env.get("WATCHDOG_PID", "")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v * 1e-6 if v > 0 else None
