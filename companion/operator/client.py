"""A small client of the operator JSON API (server.py), for `companion prompt` / `companion release`.

It talks only to the running app's own server (127.0.0.1:8765 by default, or the URL given), with
the standard library.  Answers are ``(http_status, json_body)``; a server that cannot be reached
raises :class:`ClientError`.
"""

from __future__ import annotations

import json
import os
import urllib.error
import urllib.request
from typing import Any

DEFAULT_URL = "http://127.0.0.1:8765"


class ClientError(Exception):
    pass


def base_url(url: str | None, profile: str | None) -> tuple[str, str]:
    """(base URL, token from the profile) from --url / --profile (URL wins)."""
    token = ""
    if profile:
        from companion.config import load_profile

        p = load_profile(profile).prompt
        host = "127.0.0.1" if p.host in ("0.0.0.0", "::", "") else p.host
        url = url or f"http://{host}:{p.port}"
        token = p.token
    return (url or DEFAULT_URL).rstrip("/"), token


def call(base: str, path: str, body: Any | None = None, token: str = "", timeout_s: float = 5.0) -> tuple[int, dict]:
    token = token or os.environ.get("COMPANION_TOKEN", "")
    headers = {"X-Companion-Token": token} if token else {}
    data = None
    if body is not None:
        data = json.dumps(body).encode()
        headers["Content-Type"] = "application/json"
    req = urllib.request.Request(base + path, data=data, headers=headers, method="POST" if body is not None else "GET")
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            return r.status, json.loads(r.read() or b"{}")
    except urllib.error.HTTPError as e:
        try:
            return e.code, json.loads(e.read() or b"{}")
        except ValueError:
            return e.code, {"ok": False, "error": "http", "detail": str(e)}
    except (urllib.error.URLError, OSError, ValueError) as e:
        raise ClientError(f"cannot reach the app at {base}: {getattr(e, 'reason', e)}") from None
