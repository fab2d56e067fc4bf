"""A small client of the operator JSON API (server.py), for `companion prompt` / `companion release`.

It talks only to the running app's own server (127.0.0.1:8765 by default, or the http:// URL
given), through ``http.client`` directly: no proxy settings from the environment apply, and nothing
else is ever fetched.  Answers are ``(http_status, json_body)``; a server that cannot be reached
raises :class:`ClientError`.
"""

from __future__ import annotations

import http.client
import json
import os
from typing import Any
from urllib.parse import urlsplit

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
    u = urlsplit(base + path)
    if u.scheme != "http" or not u.hostname:
        raise ClientError(f"the app's API is plain http://HOST:PORT, not {base!r}")
    conn = http.client.HTTPConnection(u.hostname, u.port or 80, timeout=timeout_s)
    try:
        conn.request("POST" if body is not None else "GET", u.path + (f"?{u.query}" if u.query else ""),
                     body=data, headers=headers)
        r = conn.getresponse()
        raw = r.read()
        try:
            return r.status, json.loads(raw or b"{}")
        except ValueError:
            return r.status, {"ok": False, "error": "http", "detail": raw[:200].decode("utf-8", "replace")}
    except OSError as e:
        raise ClientError(f"cannot reach the app at {base}: {e}") from None
    finally:
        conn.close()
