"""The lockstep simulator's camera: renders the world at the instants its driver asks for.

:class:`RenderedCamera` is the :class:`~companion.protocols.CameraSource` the app is built with in
lockstep (``start`` / ``latest`` / ``close`` exist; the driver feeds each frame to the perception
stage itself, at the camera instant, so ``latest`` has nothing to hand out).  ``grab`` renders
the vehicle's view at scenario time ``t_world`` and stamps the frame with the simulated time.

Pixels are drawn only when something looks at them (a detector, the video, a recording, the
frame hash): with the oracle perception and no video the frame carries the true box and a
zero-cost black image of the right size (``np.broadcast_to``), which is honest -- the oracle and
the tracker with its template layer off never read a pixel -- and keeps the flight faster than
real time.  ``sha256`` hashes every rendered image in order (the determinism check).
"""

from __future__ import annotations

import hashlib
import time

import numpy as np

from companion.messages import Frame
from companion.sim.render.renderer import Renderer


class RenderedCamera:
    name = "lockstep-renderer"

    def __init__(self, world, camera, *, seed: int, noise_std: float = 2.0, exposure_s: float = 0.008,
                 pixels: bool = True):
        self.renderer = Renderer(world, camera, seed=seed, noise_std=noise_std, exposure_s=exposure_s)
        self.pixels = bool(pixels)
        self.ended = False
        self.dropped = 0
        self.seq = 0
        self.rendered = 0
        self.render_s = 0.0  # wall time spent rendering (a speed figure, not part of the flight)
        self._hash = hashlib.sha256()
        self._blank = np.broadcast_to(np.zeros((1, 1, 3), np.uint8), (camera.height_px, camera.width_px, 3))

    def grab(self, t_s: float, t_world: float, pos_ned, R_frd_to_ned, omega_frd) -> tuple[Frame, dict]:
        """The frame at simulated time ``t_s`` and its truth record (``kind: frame``)."""
        seq = self.seq
        self.seq += 1
        t0 = time.perf_counter()
        if self.pixels:
            res = self.renderer.render(t_world, pos_ned, R_frd_to_ned, omega_frd, seq=seq)
            img, truth, in_img, vis = res.image_bgr, res.truth_box_xywh_px, res.in_image_box_xywh_px, res.visible_fraction
            self._hash.update(np.ascontiguousarray(img))  # the buffer itself: no 1.5 MB copy per frame
            self.rendered += 1
        else:
            truth, in_img, vis = self.renderer.target_truth(t_world, pos_ned, R_frd_to_ned)
            img = self._blank
        self.render_s += time.perf_counter() - t0
        r2 = (lambda b: None if b is None else [round(float(x), 2) for x in b])
        rec = {"kind": "frame", "seq": seq, "t_s": t_s, "t_world": t_world, "truth": r2(truth), "in_image": r2(in_img),
               "visible": round(float(vis), 3)}
        return Frame(t_s=t_s, seq=seq, image_bgr=img, truth_box_xywh_px=truth), rec

    @property
    def sha256(self) -> str | None:
        return self._hash.hexdigest() if self.rendered else None

    # CameraSource
    def start(self) -> None:
        pass

    def latest(self):
        return None

    def close(self) -> None:
        self.ended = True
