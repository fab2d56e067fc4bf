"""How an operator picks the target: a thread-safe inbox of prompts, validated on the way in.

Prompts are in pixels of the full camera frame (u right, v down, origin top-left):
``PointPrompt(x_px, y_px)`` (the paper's click), ``BoxPrompt(box_xywh_px)`` and ``Release()``
(stop following: the app hands back to PX4).  :meth:`PromptInbox.put` raises ``ValueError`` with
a message naming the problem (not finite, outside the frame, empty box); the app drains it with
:meth:`PromptInbox.take` once per control tick.  The inbox is bounded (newest prompts win) so a
flood of requests cannot grow memory.  The HTTP / JSON server that fills it lives in
``companion/operator/``; ``--prompt X,Y`` goes through :func:`parse_prompt_arg`.
"""

from __future__ import annotations

import math
import threading
from collections import deque
from dataclasses import dataclass

from companion.messages import BoxPrompt, PointPrompt  # the tracker's start prompts (re-exported)


@dataclass(frozen=True, slots=True)
class Release:
    pass


Prompt = PointPrompt | BoxPrompt | Release


def _finite(name: str, v) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{name} must be finite, got {v!r}")
    return f


def validate_prompt(p, frame_size_wh_px: tuple[int, int] | None):
    """The prompt with float fields, or ValueError.  Inside = 0 <= x < W, 0 <= y < H."""
    if isinstance(p, Release):
        return p
    if isinstance(p, PointPrompt):
        x, y = _finite("x_px", p.x_px), _finite("y_px", p.y_px)
        if frame_size_wh_px is not None:
            w, h = frame_size_wh_px
            if not (0.0 <= x < w and 0.0 <= y < h):
                raise ValueError(f"point ({x:g}, {y:g}) is outside the {w}x{h} frame")
        return PointPrompt(x, y)
    if isinstance(p, BoxPrompt):
        b = tuple(p.box_xywh_px)
        if len(b) != 4:
            raise ValueError(f"box must be (x, y, w, h), got {len(b)} values")
        x, y, bw, bh = (_finite(n, v) for n, v in zip(("x", "y", "w", "h"), b))
        if bw <= 0 or bh <= 0:
            raise ValueError(f"box width and height must be > 0, got {bw:g} x {bh:g}")
        if frame_size_wh_px is not None:
            w, h = frame_size_wh_px
            if x < 0 or y < 0 or x + bw > w or y + bh > h:
                raise ValueError(f"box ({x:g}, {y:g}, {bw:g}, {bh:g}) is not inside the {w}x{h} frame")
        return BoxPrompt((x, y, bw, bh))
    raise ValueError(f"not a prompt: {p!r} (expected PointPrompt, BoxPrompt or Release)")


class PromptInbox:
    """Thread-safe, bounded inbox.  ``put`` from any thread, ``take`` from the app's loop."""

    def __init__(self, frame_size_wh_px: tuple[int, int] | None = None, max_items: int = 16):
        self._lock = threading.Lock()
        self._items: deque = deque(maxlen=max_items)
        self._size = frame_size_wh_px
        self.accepted = 0
        self.rejected = 0

    def set_frame_size(self, width_px: int, height_px: int) -> None:
        with self._lock:
            self._size = (int(width_px), int(height_px))

    @property
    def frame_size_wh_px(self) -> tuple[int, int] | None:
        return self._size

    def put(self, prompt) -> None:
        with self._lock:
            try:
                p = validate_prompt(prompt, self._size)
            except ValueError:
                self.rejected += 1
                raise
            self._items.append(p)
            self.accepted += 1

    def take(self) -> list:
        with self._lock:
            out = list(self._items)
            self._items.clear()
        return out


def parse_prompt_arg(text: str) -> PointPrompt | BoxPrompt:
    """``"X,Y"`` -> PointPrompt, ``"X,Y,W,H"`` -> BoxPrompt (pixels); ValueError otherwise."""
    parts = [s.strip() for s in str(text).split(",")]
    if len(parts) not in (2, 4) or any(not s for s in parts):
        raise ValueError(f"--prompt {text!r}: expected X,Y (a point) or X,Y,W,H (a box) in pixels")
    vals = [_finite(n, s) for n, s in zip(("x", "y", "w", "h"), parts)]
    if len(vals) == 2:
        return PointPrompt(vals[0], vals[1])
    return validate_prompt(BoxPrompt(tuple(vals)), None)
