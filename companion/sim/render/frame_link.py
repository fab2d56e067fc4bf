"""Frames from the simulator process to the app over TCP on 127.0.0.1: newest frame only.

Wire format, per frame: a fixed header ``<4s I d I I 4f B I`` = magic ``b"CSF1"``, seq, t_s
(``time.monotonic()`` of the render instant: one clock for every process on the host), width,
height, the target's true box (x, y, w, h px), has_truth (0/1), payload length; then the raw BGR
bytes (height x width x 3, uint8).

* :class:`FrameServer` (simulator side): accepts any number of clients; ``publish`` never blocks:
  each client has a one-frame slot and its own sender thread, a frame not yet sent when the next
  one comes is dropped (``dropped`` counts them per server).
* The client acks (``<I`` seq) each frame ``latest()`` hands out; ``FrameServer.consumed_seq()``
  lets the simulator skip rendering frames nobody would take (its ``demand`` mode).
* :class:`SimCameraClient` (app side) implements :class:`companion.protocols.CameraSource`:
  a reader thread keeps only the newest frame; ``dropped`` counts frames overwritten before
  ``latest()`` took them; ``ended`` turns True when the connection closes or cannot be made.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time

import numpy as np

from companion.messages import Frame

log = logging.getLogger(__name__)

HEADER = struct.Struct("<4sIdII4fBI")
ACK = struct.Struct("<I")  # client -> server: seq of the frame latest() handed out
MAGIC = b"CSF1"


def encode_header(seq: int, t_s: float, w: int, h: int, truth, nbytes: int) -> bytes:
    box = truth if truth is not None else (0.0, 0.0, 0.0, 0.0)
    return HEADER.pack(MAGIC, seq & 0xFFFFFFFF, float(t_s), w, h, *map(float, box), 1 if truth is not None else 0, nbytes)


class _Client:
    def __init__(self, sock: socket.socket, server: "FrameServer"):
        self.sock = sock
        self.server = server
        self.cv = threading.Condition()
        self.slot: tuple[bytes, memoryview] | None = None
        self.alive = True
        self.consumed_seq = -1  # the newest frame the client's owner took (acks from the client)
        self.thread = threading.Thread(target=self._run, name="frame-sender", daemon=True)
        self.thread.start()
        self.ack_thread = threading.Thread(target=self._acks, name="frame-acks", daemon=True)
        self.ack_thread.start()

    def _acks(self) -> None:
        try:
            while self.alive:
                b = _recv_exact(self.sock, ACK.size)
                if b is None:
                    break
                self.consumed_seq = max(self.consumed_seq, ACK.unpack(b)[0])
        except OSError:
            pass

    def put(self, header: bytes, payload: memoryview) -> None:
        with self.cv:
            if self.slot is not None:
                self.server.dropped += 1
            self.slot = (header, payload)
            self.cv.notify()

    def _run(self) -> None:
        try:
            while self.alive:
                with self.cv:
                    while self.slot is None and self.alive:
                        self.cv.wait(0.5)
                    if not self.alive:
                        break
                    header, payload = self.slot
                    self.slot = None
                self.sock.sendall(header)
                self.sock.sendall(payload)
        except OSError:
            pass
        finally:
            self.alive = False
            # shutdown before close: a close() alone, while the ack thread is blocked in recv on
            # this socket, sends no FIN (Linux keeps it open for that call) and the client would
            # never see the end (seen as a flaky test under load)
            for op in (lambda: self.sock.shutdown(socket.SHUT_RDWR), self.sock.close):
                try:
                    op()
                except OSError:
                    pass

    def close(self) -> None:
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        with self.cv:
            self.alive = False
            self.cv.notify()


class FrameServer:
    def __init__(self, host: str = "127.0.0.1", port: int = 0):
        self._lsock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._lsock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._lsock.bind((host, port))
        self._lsock.listen(4)
        self.host, self.port = self._lsock.getsockname()[:2]
        self.clients: list[_Client] = []
        self.dropped = 0
        self.published = 0
        self._lock = threading.Lock()
        self._open = True
        self._thread = threading.Thread(target=self._accept, name="frame-accept", daemon=True)
        self._thread.start()

    def _accept(self) -> None:
        while self._open:
            try:
                s, _ = self._lsock.accept()
            except OSError:
                break
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self.clients.append(_Client(s, self))

    def consumed_seq(self) -> int | None:
        """The newest frame seq any client's owner took, or None without clients."""
        with self._lock:
            alive = [c for c in self.clients if c.alive]
            return max(c.consumed_seq for c in alive) if alive else None

    @property
    def n_clients(self) -> int:
        with self._lock:
            return sum(c.alive for c in self.clients)

    def publish(self, seq: int, t_s: float, image_bgr: np.ndarray, truth) -> None:
        img = np.ascontiguousarray(image_bgr, dtype=np.uint8)
        h, w = img.shape[:2]
        payload = memoryview(img).cast("B")
        header = encode_header(seq, t_s, w, h, truth, payload.nbytes)
        with self._lock:
            self.clients = [c for c in self.clients if c.alive]
            for c in self.clients:
                c.put(header, payload)
        self.published += 1

    def close(self) -> None:
        self._open = False
        try:
            self._lsock.close()
        except OSError:
            pass
        with self._lock:
            for c in self.clients:
                c.close()


def _recv_exact(sock: socket.socket, n: int, buf: bytearray | None = None) -> memoryview | None:
    out = buf if buf is not None and len(buf) == n else bytearray(n)
    view = memoryview(out)
    got = 0
    while got < n:
        k = sock.recv_into(view[got:], n - got)
        if k == 0:
            return None
        got += k
    return view


class SimCameraClient:
    """CameraSource reading a :class:`FrameServer` at ``host:port``."""

    def __init__(self, host: str, port: int, cfg=None, connect_timeout_s: float = 10.0):
        self.host, self.port = host, int(port)
        self.cfg = cfg
        self.connect_timeout_s = float(connect_timeout_s)
        self.ended = False
        self.dropped = 0
        self.received = 0
        self._lock = threading.Lock()
        self._newest: Frame | None = None
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.error: str | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="sim-camera", daemon=True)
            self._thread.start()

    def _connect(self) -> socket.socket | None:
        deadline = time.monotonic() + self.connect_timeout_s
        while not self._stop.is_set():
            try:
                s = socket.create_connection((self.host, self.port), timeout=1.0)
                s.settimeout(None)
                return s
            except OSError as e:
                if time.monotonic() > deadline:
                    self.error = f"cannot connect to sim://{self.host}:{self.port}: {e}"
                    return None
                time.sleep(0.1)
        return None

    def _run(self) -> None:
        s = self._connect()
        if s is None:
            self.ended = True
            if self.error:
                log.error(self.error)
            return
        self._sock = s
        try:
            while not self._stop.is_set():
                hv = _recv_exact(s, HEADER.size)
                if hv is None:
                    break
                magic, seq, t_s, w, h, bx, by, bw, bh, has, n = HEADER.unpack(hv)
                if magic != MAGIC or n != w * h * 3:
                    self.error = "bad frame header from the simulator"
                    log.error(self.error)
                    break
                pv = _recv_exact(s, n)
                if pv is None:
                    break
                img = np.frombuffer(pv, np.uint8).reshape(h, w, 3)
                frame = Frame(t_s=t_s, seq=seq, image_bgr=img, truth_box_xywh_px=(bx, by, bw, bh) if has else None)
                with self._lock:
                    if self._newest is not None:
                        self.dropped += 1
                    self._newest = frame
                    self.received += 1
        except OSError as e:
            if not self._stop.is_set():
                self.error = f"simulator camera link lost: {e}"
        finally:
            self.ended = True
            try:
                s.close()
            except OSError:
                pass

    def latest(self) -> Frame | None:
        with self._lock:
            f, self._newest = self._newest, None
        if f is not None and self._sock is not None:
            try:  # tell the simulator this frame was taken (it may skip rendering frames nobody takes)
                self._sock.send(ACK.pack(f.seq & 0xFFFFFFFF), socket.MSG_DONTWAIT)
            except OSError:
                pass
        return f

    def close(self) -> None:
        self._stop.set()
        if self._sock is not None:
            try:
                self._sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        if self._thread is not None:
            self._thread.join(timeout=2.0)
