"""The operator JSON API against the real server on a fresh port: good commands and every bad input.

Each bad input must get a clear JSON error (status + code) and change nothing (no command reaches
the app).  The app side is a plain recorder of calls (OperatorCommands); frames are 960x544.
"""

from __future__ import annotations

import asyncio
import json

import numpy as np
import pytest

from companion.config import PromptConfig
from companion.messages import Frame
from companion.operator.liveview import LiveView
from companion.operator.server import OperatorServer, RateLimiter

W, H = 960, 544


class Calls:
    """Stands in for the app: records what the server asked for."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []

    def prompt_point(self, x, y):
        self.calls.append(("point", x, y))

    def prompt_box(self, box):
        self.calls.append(("box", tuple(box)))

    def release(self):
        self.calls.append(("release",))


async def request(port: int, method: str, path: str, body: bytes | None = None,
                  headers: dict[str, str] | None = None, raw: bytes | None = None) -> tuple[int, dict, dict]:
    """One HTTP/1.1 request over a raw socket (so malformed requests can be sent too)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    if raw is None:
        hdr = {"Host": "127.0.0.1"}
        if body is not None:
            hdr["Content-Length"] = str(len(body))
            hdr.setdefault("Content-Type", "application/json")
        hdr.update(headers or {})
        raw = (f"{method} {path} HTTP/1.1\r\n" + "".join(f"{k}: {v}\r\n" for k, v in hdr.items()) + "\r\n").encode()
        raw += body or b""
    writer.write(raw)
    await writer.drain()
    data = await asyncio.wait_for(reader.read(-1), 10)
    writer.close()
    head, _, payload = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    status = int(lines[0].split()[1])
    rh = {k.strip().lower(): v.strip() for k, v in (ln.split(":", 1) for ln in lines[1:] if ":" in ln)}
    return status, (json.loads(payload) if rh.get("content-type") == "application/json" else {}), rh


def post(port, path, obj, **kw):
    return request(port, "POST", path, json.dumps(obj).encode(), **kw)


@pytest.fixture
async def srv():
    servers = []

    async def make(**cfg):
        base = dict(host="127.0.0.1", port=0, max_body_bytes=256, max_requests_per_s=1000.0)
        base.update(cfg)
        calls = Calls()
        s = OperatorServer(PromptConfig(**base), calls, LiveView(max_fps=30), frame_size_fn=lambda: (W, H))
        await s.start()
        servers.append(s)
        return s, calls

    yield make
    for s in servers:
        await s.stop()


async def test_good_point_box_release_and_status(srv):
    s, calls = await srv()
    st, j, _ = await post(s.port, "/api/prompt", {"x": 100, "y": 200.5})
    assert st == 202 and j == {"ok": True, "accepted": {"kind": "point", "x": 100.0, "y": 200.5}}
    st, j, _ = await post(s.port, "/api/prompt", {"box": [10, 20, 30, 40]})
    assert st == 202 and j["accepted"]["box"] == [10.0, 20.0, 30.0, 40.0]
    st, j, _ = await request(s.port, "POST", "/api/release")  # no body at all is fine
    assert st == 202
    st, j, _ = await post(s.port, "/api/release", {})
    assert st == 202
    assert calls.calls == [("point", 100.0, 200.5), ("box", (10.0, 20.0, 30.0, 40.0)), ("release",), ("release",)]
    st, j, _ = await request(s.port, "GET", "/api/status")
    assert st == 200 and j["ok"] and j["status"]["track_state"] == "idle" and j["status"]["frame_wh_px"] == [W, H]
    st, _, rh = await request(s.port, "GET", "/")
    assert st == 200 and rh["content-type"].startswith("text/html")


@pytest.mark.parametrize("body,code", [
    (b"{not json", "bad_json"),
    (b'{"x": NaN, "y": 1}', "bad_json"),
    (b'{"x": Infinity, "y": 1}', "bad_json"),
    (b"\xff\xfe", "bad_json"),
    (b"", "bad_json"),
])
async def test_malformed_json(srv, body, code):
    s, calls = await srv()
    st, j, _ = await request(s.port, "POST", "/api/prompt", body,
                             headers={"Content-Length": str(len(body)), "Content-Type": "application/json"})
    assert (st, j["ok"], j["error"]) == (400, False, code) and j["detail"]
    assert calls.calls == []


@pytest.mark.parametrize("obj", [
    {"x": "100", "y": 5}, {"x": True, "y": 5}, {"x": None, "y": 5}, {"x": [1], "y": 2}, {"x": 1},
    {"x": 1, "y": 2, "z": 3}, {}, [1, 2], 5, "x", {"box": [1, 2, 3]}, {"box": "1,2,3,4"},
    {"box": [1, 2, 3, "4"]}, {"box": [1, 2, 0, 4]}, {"box": [1, 2, 3, -4]}
])
async def test_wrong_types(srv, obj):
    s, calls = await srv()
    st, j, _ = await post(s.port, "/api/prompt", obj)
    assert (st, j["error"]) == (422, "bad_prompt"), j
    assert calls.calls == []


async def test_overflowing_number_is_not_finite(srv):
    s, calls = await srv()
    st, j, _ = await request(s.port, "POST", "/api/prompt", b'{"x": 1e400, "y": 1}')
    assert (st, j["error"]) == (422, "bad_prompt") and "finite" in j["detail"]
    assert calls.calls == []


@pytest.mark.parametrize("obj", [
    {"x": -1, "y": 10}, {"x": W, "y": 10}, {"x": 10, "y": H}, {"x": 10, "y": -0.01}, {"x": 1e9, "y": 1},
    {"box": [-1, 0, 10, 10]}, {"box": [W - 5, 0, 10, 10]}, {"box": [0, H - 5, 10, 10]},
])
async def test_outside_frame(srv, obj):
    s, calls = await srv()
    st, j, _ = await post(s.port, "/api/prompt", obj)
    assert (st, j["error"]) == (422, "outside_frame"), j
    assert str(W) in j["detail"]
    assert calls.calls == []


async def test_frame_size_follows_the_camera(srv):
    s, calls = await srv()
    lv = s.liveview
    s.frame_size_fn = lambda: lv.frame_size_wh() or (W, H)
    lv.on_frame(Frame(t_s=0.0, seq=1, image_bgr=np.zeros((100, 200, 3), np.uint8)))
    st, j, _ = await post(s.port, "/api/prompt", {"x": 300, "y": 50})  # inside 960x544, outside 200x100
    assert (st, j["error"]) == (422, "outside_frame")
    assert calls.calls == []


async def test_token(srv):
    s, calls = await srv(token="s3cret")
    for hdrs, path, want in [({}, "/api/prompt", (401, "token_missing")),
                             ({"X-Companion-Token": "wrong"}, "/api/prompt", (403, "token_wrong")),
                             ({}, "/api/prompt?token=nope", (403, "token_wrong")),
                             ({"X-Companion-Token": ""}, "/api/release", (401, "token_missing"))]:
        st, j, _ = await post(s.port, path, {"x": 1, "y": 1}, headers=hdrs)
        assert (st, j["error"]) == want
    for path in ("/api/status", "/stream.mjpg"):
        st, j, _ = await request(s.port, "GET", path)
        assert (st, j["error"]) == (401, "token_missing")
    assert calls.calls == []
    st, _, _ = await post(s.port, "/api/prompt", {"x": 1, "y": 1}, headers={"X-Companion-Token": "s3cret"})
    assert st == 202
    st, _, _ = await post(s.port, "/api/release?token=s3cret", {})
    assert st == 202
    assert calls.calls == [("point", 1.0, 1.0), ("release",)]


async def test_foreign_host_header_is_refused_without_token(srv):
    s, calls = await srv()
    for host in ("evil.example", "evil.example:8765", "127.0.0.1.evil.example"):
        st, j, _ = await post(s.port, "/api/prompt", {"x": 1, "y": 1}, headers={"Host": host})
        assert (st, j["error"]) == (403, "bad_host")
        st, j, _ = await request(s.port, "GET", "/api/status", headers={"Host": host})
        assert (st, j["error"]) == (403, "bad_host")
    assert calls.calls == []
    for host in ("127.0.0.1", f"127.0.0.1:{s.port}", f"localhost:{s.port}", f"[::1]:{s.port}"):
        st, _, _ = await post(s.port, "/api/release", {}, headers={"Host": host})
        assert st == 202
    s2, _ = await srv(token="t")  # with a token any name is fine
    st, _, _ = await post(s2.port, "/api/release", {}, headers={"Host": "drone.local", "X-Companion-Token": "t"})
    assert st == 202


def test_recording_manifest_never_holds_the_token(tmp_path):
    from companion.config import load_profile
    from companion.operator.recorder import Recorder

    prof = load_profile("indoor").with_overrides({"prompt.host": "0.0.0.0", "prompt.token": "hunter2"})
    Recorder(tmp_path / "r", prof).start().close()
    data = b"".join(p.read_bytes() for p in (tmp_path / "r").glob("*.mcap"))  # the whole flight log
    assert b"hunter2" not in data and b"<redacted>" in data


def test_token_required_off_loopback():
    with pytest.raises(ValueError, match="token"):
        PromptConfig(host="0.0.0.0", token="")
    assert PromptConfig(host="0.0.0.0", token="t").token == "t"


async def test_oversize_body_is_refused_unread(srv):
    s, calls = await srv(max_body_bytes=256)
    big = json.dumps({"x": 1, "y": 2, "pad": "a" * 5000}).encode()
    st, j, _ = await request(s.port, "POST", "/api/prompt", big)
    assert (st, j["error"]) == (413, "body_too_large") and "256" in j["detail"]
    # A lying Content-Length is judged by its value before anything is read.
    st, j, _ = await request(s.port, "POST", "/api/prompt", b"{}", headers={"Content-Length": "100000000"})
    assert (st, j["error"]) == (413, "body_too_large")
    assert calls.calls == []


@pytest.mark.parametrize("raw,want", [
    (b"GARBAGE\r\n\r\n", (400, "bad_request")),
    (b"POST /api/prompt HTTP/1.1\r\nContent-Type: application/json\r\n\r\n", (411, "length_required")),
    (b"POST /api/prompt HTTP/1.1\r\nTransfer-Encoding: chunked\r\nContent-Type: application/json\r\n\r\n"
     b"5\r\n{\"x\":\r\n0\r\n\r\n", (411, "length_required")),
    (b"POST /api/prompt HTTP/1.1\r\nContent-Length: -3\r\n\r\n", (400, "bad_request")),
    (b"POST /api/prompt HTTP/1.1\r\nContent-Length: ten\r\n\r\n", (400, "bad_request")),
    (b"POST /api/prompt HTTP/1.1\r\nContent-Length: 15\r\nContent-Type: text/plain\r\n\r\n{\"x\":1,\"y\":1} ", (415, "not_json")),
    (b"POST /api/prompt HTTP/1.1\r\nContent-Length: 13\r\n\r\n{\"x\":1,\"y\":1}", (415, "not_json")),
    (b"GET /api/prompt HTTP/1.1\r\n\r\n", (405, "method_not_allowed")),
    (b"POST /api/status HTTP/1.1\r\nContent-Length: 0\r\n\r\n", (405, "method_not_allowed")),
    (b"GET /etc/passwd HTTP/1.1\r\n\r\n", (404, "not_found")),
    (b"GET / HTTP/1.1\r\nX-Big: " + b"a" * 20000 + b"\r\n\r\n", (431, "headers_too_large")),
])
async def test_malformed_http(srv, raw, want):
    s, calls = await srv()
    st, j, _ = await request(s.port, "", "", raw=raw)
    assert (st, j["error"]) == want, j
    assert j["ok"] is False and j["detail"]
    assert calls.calls == []


async def test_release_with_a_body_is_refused(srv):
    s, calls = await srv()
    st, j, _ = await post(s.port, "/api/release", {"x": 1})
    assert (st, j["error"]) == (422, "bad_prompt")
    assert calls.calls == []


async def test_flood_gets_429_and_changes_nothing(srv):
    s, calls = await srv(max_requests_per_s=2.0)
    results = await asyncio.gather(*[post(s.port, "/api/prompt", {"x": i, "y": 1}) for i in range(12)])
    codes = [r[0] for r in results]
    assert codes.count(429) >= 8, codes  # burst is 2; a loaded machine may refill one or two
    accepted = [r[1]["accepted"]["x"] for r in results if r[0] == 202]
    assert sorted(c[1] for c in calls.calls) == sorted(accepted)
    for st, j, rh in results:
        if st == 429:
            assert j["error"] == "too_many_requests" and int(rh["retry-after"]) >= 1


def test_rate_limiter_refills():
    now = [0.0]
    lim = RateLimiter(2.0, clock=lambda: now[0])
    assert [lim.allow("a")[0] for _ in range(3)] == [True, True, False]
    assert lim.allow("b")[0]  # per client
    now[0] += 0.5
    assert lim.allow("a")[0] and not lim.allow("a")[0]


async def test_not_ready_without_app(srv):
    s, _ = await srv()
    s.commands = None
    st, j, _ = await post(s.port, "/api/prompt", {"x": 1, "y": 1})
    assert (st, j["error"]) == (503, "not_ready")


async def test_app_side_refusal_is_a_422(srv):
    s, calls = await srv()

    def refuse(x, y):
        raise ValueError("no detection near the click")

    calls.prompt_point = refuse
    st, j, _ = await post(s.port, "/api/prompt", {"x": 1, "y": 1})
    assert (st, j["error"], j["detail"]) == (422, "bad_prompt", "no detection near the click")


async def test_stream_sends_annotated_jpegs_and_drops_for_slow_viewers(srv):
    s, _ = await srv()
    lv = s.liveview
    reader, writer = await asyncio.open_connection("127.0.0.1", s.port)
    writer.write(b"GET /stream.mjpg HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    await writer.drain()
    head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
    assert b"multipart/x-mixed-replace" in head
    img = np.full((H, W, 3), 40, np.uint8)
    for seq in range(1, 50):  # many more frames than the viewer reads: no backlog may form
        lv.on_frame(Frame(t_s=seq * 0.01, seq=seq, image_bgr=img))
        await asyncio.sleep(0.002)
    part = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 5)
    n = int([ln for ln in part.split(b"\r\n") if ln.lower().startswith(b"content-length")][0].split(b":")[1])
    jpeg = await reader.readexactly(n)
    assert jpeg[:2] == b"\xff\xd8"
    import cv2
    dec = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert dec.shape == (H, W, 3)
    writer.close()
    assert lv.encoded < 49  # frames were skipped, not queued


async def _cli(*argv: str) -> tuple[int, str]:
    import sys

    p = await asyncio.create_subprocess_exec(sys.executable, "-m", "companion", *argv,
                                             stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT)
    out, _ = await asyncio.wait_for(p.communicate(), 60)
    return p.returncode, out.decode()


async def test_cli_prompt_and_release(srv):
    s, calls = await srv(token="tok")
    url = f"http://127.0.0.1:{s.port}"
    rc, out = await _cli("prompt", "120", "80", "--url", url, "--token", "tok")
    assert rc == 0 and "accepted" in out
    rc, out = await _cli("prompt", "10", "20", "30", "40", "--url", url, "--token", "tok")
    assert rc == 0
    rc, out = await _cli("prompt", "5000", "80", "--url", url, "--token", "tok")
    assert rc == 1 and "outside_frame" in out
    rc, out = await _cli("release", "--url", url)
    assert rc == 1 and "token_missing" in out
    rc, out = await _cli("release", "--url", url, "--token", "tok")
    assert rc == 0
    assert calls.calls == [("point", 120.0, 80.0), ("box", (10.0, 20.0, 30.0, 40.0)), ("release",)]
    rc, out = await _cli("release", "--url", "http://127.0.0.1:1")
    assert rc == 2 and "cannot reach" in out
