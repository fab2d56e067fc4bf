"""The operator's HTTP server: live view, click-to-select, release, status (stdlib asyncio only).

Bound to ``profile.prompt.host:port`` (127.0.0.1:8765 by default).  Bound off loopback the profile
must carry ``prompt.token`` (companion.config enforces it); whenever a token is set, every ``/api/`` and
``/stream.mjpg`` request must carry it, as the header ``X-Companion-Token: T`` or the query
parameter ``?token=T``.

JSON API (every answer is JSON ``{"ok": true, ...}`` or ``{"ok": false, "error": CODE, "detail": TEXT}``)::

    POST /api/prompt   {"x": 412.5, "y": 230}          click point in FRAME pixels (0 <= x < W, 0 <= y < H)
                       {"box": [x, y, w, h]}           or a box (x_left, y_top, width, height), inside the frame
                       -> 202 {"ok": true, "accepted": {"kind": "point", "x": .., "y": ..}}
    POST /api/release  (empty body or {})              end tracking, hand back to PX4 (HOLD)  -> 202
    GET  /api/status   -> 200 {"ok": true, "status": {flight_state, track_state, offboard_active, armed,
                       link_ok, flight_mode, target_box_xywh_px, detections_xywh_px (first 50), frame_wh_px,
                       counters, server, ...}}
    GET  /stream.mjpg  multipart/x-mixed-replace JPEG stream (white: detections, red: target)
    GET  /             the live view page (static/index.html)

The page itself needs no token; open it as ``http://HOST:PORT/?token=T`` and it sends the token
with every call.  Without a token (loopback only) the ``Host`` header must name the loopback host or
the bound address, so a web page cannot reach the API through DNS rebinding.

POST bodies must be ``Content-Type: application/json`` (this also keeps a web page from posting
to the loopback server with a plain form).  Errors, each of which changes nothing:

    400 bad_request      unparsable request line / headers, bad Content-Length
    400 bad_json         body is not JSON (NaN / Infinity rejected too)
    401 token_missing    a token is configured and none was sent
    403 token_wrong      the token sent is not the configured one
    403 bad_host         no token configured and the Host header is not a loopback name (DNS rebinding)
    404 not_found        405 method_not_allowed     411 length_required (no Content-Length / chunked)
    413 body_too_large   Content-Length above prompt.max_body_bytes (the body is never read)
    415 not_json         Content-Type is not application/json
    422 bad_prompt       wrong keys or types (bools are not numbers), non-finite numbers, empty box
    422 outside_frame    point or box outside the current frame
    429 too_many_requests  more than prompt.max_requests_per_s from one client (token bucket, burst =
                       one second's worth); ``Retry-After`` says when to come back
    503 not_ready        the app behind the server cannot take the command now
    431 headers_too_large, 408 timeout (slow client)
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import math
import time
from dataclasses import dataclass
from importlib import resources
from typing import Any, Callable, Protocol
from urllib.parse import parse_qs, urlsplit

from companion.config import PromptConfig
from companion.operator.liveview import LiveView

log = logging.getLogger(__name__)

_REASONS = {200: "OK", 202: "Accepted", 400: "Bad Request", 401: "Unauthorized", 403: "Forbidden",
            404: "Not Found", 405: "Method Not Allowed", 408: "Request Timeout", 411: "Length Required",
            413: "Payload Too Large", 415: "Unsupported Media Type", 422: "Unprocessable Entity",
            429: "Too Many Requests", 431: "Request Header Fields Too Large", 500: "Internal Server Error",
            503: "Service Unavailable"}
_HEADER_LIMIT = 16384
_MAX_STREAMS = 8


class OperatorCommands(Protocol):
    """What the server asks of the app.  Each may raise ValueError (-> 422) or RuntimeError (-> 503)."""

    def prompt_point(self, x_px: float, y_px: float) -> None: ...

    def prompt_box(self, box_xywh_px: tuple[float, float, float, float]) -> None: ...

    def release(self) -> None: ...


class ApiError(Exception):
    def __init__(self, status: int, code: str, detail: str, headers: dict[str, str] | None = None):
        super().__init__(detail)
        self.status, self.code, self.detail, self.headers = status, code, detail, headers or {}


@dataclass
class _Bucket:
    tokens: float
    t_s: float


class RateLimiter:
    """Token bucket per client address: ``rate`` per second, burst ``max(1, rate)``."""

    def __init__(self, rate_per_s: float, clock: Callable[[], float] = time.monotonic):
        self.rate = float(rate_per_s)
        self.burst = max(1.0, self.rate)
        self._clock = clock
        self._buckets: dict[str, _Bucket] = {}

    def allow(self, key: str) -> tuple[bool, float]:
        now = self._clock()
        b = self._buckets.get(key)
        if b is None:
            if len(self._buckets) > 1024:  # many clients: forget the idle ones
                self._buckets = {k: v for k, v in self._buckets.items() if now - v.t_s < 60.0}
            b = self._buckets[key] = _Bucket(self.burst, now)
        b.tokens = min(self.burst, b.tokens + (now - b.t_s) * self.rate)
        b.t_s = now
        if b.tokens >= 1.0:
            b.tokens -= 1.0
            return True, 0.0
        return False, (1.0 - b.tokens) / self.rate


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number JSON allows")


def _number(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ApiError(422, "bad_prompt", f"{name} must be a number, got {type(v).__name__}")
    f = float(v)
    if not math.isfinite(f):
        raise ApiError(422, "bad_prompt", f"{name} must be finite")
    return f


def parse_prompt(body: Any, frame_wh: tuple[int, int]) -> dict[str, Any]:
    """Validate a prompt body against the frame size; returns {"kind": "point"|"box", ...}."""
    w, h = frame_wh
    if not isinstance(body, dict):
        raise ApiError(422, "bad_prompt", 'body must be an object: {"x": X, "y": Y} or {"box": [x, y, w, h]}')
    keys = set(body)
    if keys == {"x", "y"}:
        x, y = _number(body["x"], "x"), _number(body["y"], "y")
        if not (0.0 <= x < w and 0.0 <= y < h):
            raise ApiError(422, "outside_frame", f"point ({x:g}, {y:g}) outside the {w}x{h} frame")
        return {"kind": "point", "x": x, "y": y}
    if keys == {"box"}:
        b = body["box"]
        if not isinstance(b, list) or len(b) != 4:
            raise ApiError(422, "bad_prompt", "box must be a list [x, y, w, h] of 4 numbers")
        bx, by, bw, bh = (_number(v, f"box[{i}]") for i, v in enumerate(b))
        if bw <= 0 or bh <= 0:
            raise ApiError(422, "bad_prompt", "box width and height must be > 0")
        if bx < 0 or by < 0 or bx + bw > w or by + bh > h:
            raise ApiError(422, "outside_frame", f"box {[bx, by, bw, bh]} not inside the {w}x{h} frame")
        return {"kind": "box", "box": [bx, by, bw, bh]}
    raise ApiError(422, "bad_prompt", f'expected keys {{"x", "y"}} or {{"box"}}, got {sorted(keys)}')


class OperatorServer:
    """The HTTP server.  ``await start()`` binds; ``await stop()`` closes it and every stream."""

    def __init__(self, cfg: PromptConfig, commands: OperatorCommands | None, liveview: LiveView,
                 *, frame_size_fn: Callable[[], tuple[int, int]],
                 status_fn: Callable[[], dict[str, Any]] | None = None,
                 on_accepted: Callable[[dict[str, Any]], None] | None = None):
        self.cfg = cfg
        self.commands = commands
        self.liveview = liveview
        self.frame_size_fn = frame_size_fn
        self.status_fn = status_fn
        self.on_accepted = on_accepted  # e.g. the recorder's on_prompt
        self.limiter = RateLimiter(cfg.max_requests_per_s)
        self.counters = {"requests": 0, "accepted": 0, "rejected": 0, "stream_frames": 0}
        self._server: asyncio.base_events.Server | None = None
        self._streams: set[asyncio.StreamWriter] = set()
        self._tasks: set[asyncio.Task] = set()
        self.port: int | None = None

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        self.liveview.start(asyncio.get_running_loop())
        self._server = await asyncio.start_server(self._handle, self.cfg.host, self.cfg.port, limit=_HEADER_LIMIT)
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("operator view on http://%s:%d/", self.cfg.host, self.port)

    async def stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for w in list(self._streams):
            w.close()
        tasks = [t for t in self._tasks if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        if tasks:
            await asyncio.wait(tasks, timeout=2.0)
        if self._server is not None:
            try:
                await asyncio.wait_for(self._server.wait_closed(), 2.0)
            except asyncio.TimeoutError:
                pass
            self._server = None
        self.liveview.stop()

    @property
    def url(self) -> str:
        return f"http://{self.cfg.host}:{self.port}/"

    # ------------------------------------------------------------------ HTTP plumbing
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self._tasks.add(task)
        try:
            await self._handle_one(reader, writer)
        except (ConnectionError, asyncio.IncompleteReadError):
            pass
        except Exception:  # never let one request take the server down
            log.exception("operator server: request failed")
        finally:
            self._streams.discard(writer)
            self._tasks.discard(task)
            await self._linger(reader, writer)

    @staticmethod
    async def _linger(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        # Closing a socket with unread input (an oversize body we refused to read) makes the kernel
        # send RST, which can destroy our error answer before the client reads it: half-close,
        # discard a bounded amount of input, then close.
        try:
            if writer.can_write_eof() and not writer.is_closing():
                writer.write_eof()
            left = 1 << 20
            while left > 0:
                chunk = await asyncio.wait_for(reader.read(65536), 0.5)
                if not chunk:
                    break
                left -= len(chunk)
        except Exception:
            pass
        try:
            writer.close()
        except Exception:
            pass

    async def _handle_one(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10.0)
        except asyncio.LimitOverrunError:
            return await self._send_error(writer, ApiError(431, "headers_too_large", "request headers too large"))
        except asyncio.TimeoutError:
            return await self._send_error(writer, ApiError(408, "timeout", "request headers not received in time"))
        except asyncio.IncompleteReadError:
            return
        self.counters["requests"] += 1
        try:
            lines = head.decode("latin-1").split("\r\n")
            method, target, _version = lines[0].split(" ", 2)
            headers: dict[str, str] = {}
            for line in lines[1:]:
                if line:
                    k, v = line.split(":", 1)
                    headers[k.strip().lower()] = v.strip()
        except ValueError:
            return await self._send_error(writer, ApiError(400, "bad_request", "malformed request line or header"))
        url = urlsplit(target)
        query = parse_qs(url.query)
        peer = writer.get_extra_info("peername")
        client = str(peer[0]) if peer else "?"
        try:
            await self._route(method, url.path, query, headers, reader, writer, client)
        except ApiError as e:
            self.counters["rejected"] += 1
            await self._send_error(writer, e)

    async def _route(self, method: str, path: str, query: dict, headers: dict, reader, writer, client: str) -> None:
        if path in ("/", "/index.html"):
            if method not in ("GET", "HEAD"):
                raise ApiError(405, "method_not_allowed", "GET only", {"Allow": "GET"})
            page = resources.files("companion.operator").joinpath("static/index.html").read_bytes()
            return await self._send(writer, 200, page, "text/html; charset=utf-8")
        routes = {"/api/prompt": "POST", "/api/release": "POST", "/api/status": "GET", "/stream.mjpg": "GET"}
        if path not in routes:
            raise ApiError(404, "not_found", f"no such path {path!r}; see /api/status, /api/prompt, /api/release, /stream.mjpg")
        if method != routes[path]:
            raise ApiError(405, "method_not_allowed", f"{path} takes {routes[path]}", {"Allow": routes[path]})
        if path.startswith("/api/"):
            ok, retry = self.limiter.allow(client)
            if not ok:
                raise ApiError(429, "too_many_requests",
                               f"more than {self.cfg.max_requests_per_s:g} requests/s; retry in {retry:.2f} s",
                               {"Retry-After": str(max(1, math.ceil(retry)))})
        self._check_token(headers, query)
        self._check_host(headers)
        if path == "/api/status":
            return await self._send_json(writer, 200, {"ok": True, "status": self.status()})
        if path == "/stream.mjpg":
            return await self._stream(writer)
        body = await self._read_json(headers, reader, allow_empty=(path == "/api/release"))
        if path == "/api/prompt":
            cmd = parse_prompt(body, self.frame_size_fn())
            self._apply(cmd)
            return await self._send_json(writer, 202, {"ok": True, "accepted": cmd})
        if body not in (None, {}):
            raise ApiError(422, "bad_prompt", "release takes an empty body or {}")
        self._apply({"kind": "release"})
        return await self._send_json(writer, 202, {"ok": True, "accepted": {"kind": "release"}})

    def _check_token(self, headers: dict, query: dict) -> None:
        token = self.cfg.token
        if not token:
            return
        got = headers.get("x-companion-token")
        if got is None and query.get("token"):
            got = query["token"][0]
        if not got:
            raise ApiError(401, "token_missing", "send the token as X-Companion-Token or ?token=")
        if not hmac.compare_digest(got.encode(), token.encode()):
            raise ApiError(403, "token_wrong", "wrong token")

    _LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")

    def _check_host(self, headers: dict) -> None:
        if self.cfg.token:
            return  # the token is the protection; the server may be reached under any name
        host = headers.get("host")
        if host is None:
            return  # HTTP/1.0 clients and scripts; browsers always send Host
        name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
        if name.lower() not in self._LOOPBACK_NAMES and name != self.cfg.host:
            raise ApiError(403, "bad_host", f"Host {host!r} is not this loopback server (DNS rebinding?)")

    async def _read_json(self, headers: dict, reader: asyncio.StreamReader, allow_empty: bool) -> Any:
        if "chunked" in headers.get("transfer-encoding", "").lower():
            raise ApiError(411, "length_required", "chunked bodies are not accepted; send Content-Length")
        cl = headers.get("content-length")
        if cl is None:
            if allow_empty:
                return None
            raise ApiError(411, "length_required", "Content-Length required")
        try:
            n = int(cl)
            if n < 0:
                raise ValueError
        except ValueError:
            raise ApiError(400, "bad_request", f"bad Content-Length {cl!r}") from None
        if n > self.cfg.max_body_bytes:
            raise ApiError(413, "body_too_large", f"body of {n} bytes > {self.cfg.max_body_bytes}")
        if n == 0 and allow_empty:
            return None
        ctype = headers.get("content-type", "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise ApiError(415, "not_json", f"Content-Type must be application/json, got {ctype or 'none'!r}")
        try:
            raw = await asyncio.wait_for(reader.readexactly(n), 10.0)
        except asyncio.TimeoutError:
            raise ApiError(408, "timeout", "body not received in time") from None
        except asyncio.IncompleteReadError:
            raise ApiError(400, "bad_request", "body shorter than Content-Length") from None
        try:
            return json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
        except (UnicodeDecodeError, ValueError) as e:
            raise ApiError(400, "bad_json", f"body is not JSON: {e}") from None

    def _apply(self, cmd: dict[str, Any]) -> None:
        if self.commands is None:
            raise ApiError(503, "not_ready", "no app attached to take commands")
        try:
            if cmd["kind"] == "point":
                self.commands.prompt_point(cmd["x"], cmd["y"])
            elif cmd["kind"] == "box":
                self.commands.prompt_box(tuple(cmd["box"]))
            else:
                self.commands.release()
        except ValueError as e:
            raise ApiError(422, "bad_prompt", str(e)) from None
        except RuntimeError as e:
            raise ApiError(503, "not_ready", str(e)) from None
        self.counters["accepted"] += 1
        if self.on_accepted is not None:
            try:
                self.on_accepted(dict(cmd))
            except Exception:
                log.exception("on_accepted hook failed")

    def status(self) -> dict[str, Any]:
        st = self.liveview.status()
        if self.status_fn is not None:
            try:
                st.update(self.status_fn())
            except Exception as e:  # status must always answer
                st["status_error"] = str(e)
        if not st.get("frame_wh_px"):
            st["frame_wh_px"] = list(self.frame_size_fn())
        st["server"] = dict(self.counters)
        return st

    async def _stream(self, writer: asyncio.StreamWriter) -> None:
        if len(self._streams) >= _MAX_STREAMS:
            raise ApiError(503, "not_ready", f"at most {_MAX_STREAMS} viewers")
        self._streams.add(writer)
        writer.write(b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=frame\r\n"
                     b"Cache-Control: no-store\r\nConnection: close\r\n\r\n")
        self.liveview.add_viewer()
        seq = 0
        try:
            while True:
                jpeg, seq = await self.liveview.wait_jpeg(seq)
                writer.write(b"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: %d\r\n\r\n" % len(jpeg)
                             + jpeg + b"\r\n")
                # A slow viewer blocks only here; meanwhile newer JPEGs replace older ones, so it
                # gets the newest one next and nothing piles up.
                await asyncio.wait_for(writer.drain(), 10.0)
                self.counters["stream_frames"] += 1
        except (asyncio.TimeoutError, ConnectionError):
            pass
        finally:
            self.liveview.remove_viewer()

    async def _send(self, writer, status: int, body: bytes, ctype: str, headers: dict[str, str] | None = None) -> None:
        hdr = [f"HTTP/1.1 {status} {_REASONS.get(status, '')}", f"Content-Type: {ctype}",
               f"Content-Length: {len(body)}", "Cache-Control: no-store", "Connection: close"]
        hdr += [f"{k}: {v}" for k, v in (headers or {}).items()]
        writer.write(("\r\n".join(hdr) + "\r\n\r\n").encode("latin-1") + body)
        await writer.drain()

    async def _send_json(self, writer, status: int, obj: dict, headers: dict[str, str] | None = None) -> None:
        await self._send(writer, status, json.dumps(obj).encode(), "application/json", headers)

    async def _send_error(self, writer, e: ApiError) -> None:
        await self._send_json(writer, e.status, {"ok": False, "error": e.code, "detail": e.detail}, e.headers)
