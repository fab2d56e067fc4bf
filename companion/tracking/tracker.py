"""The multi-layered single-target tracker (method.md section 2), implementing
:class:`companion.protocols.TargetTracker`.

Layers: (1) IOU with the last chosen box, (2) IOU with the EKF prediction, (3) cosine similarity to
the appearance memory, and beyond the paper (4) an optional pixel template layer (``refiner``, see
``companion.tracking.template``) that scores boxes by IOU with its own estimate and refines the
chosen, loose proposal.  Every layer is switched by its weight in the profile (0 = off).

States (``TrackState``): IDLE (no target) -> TRACKING (a box accepted this frame) -> COASTING (no
box scored ``accept_score_min``; the EKF prediction is reported) -> LOST (coasting longer than
``coast_timeout_s``).  While COASTING or LOST a box must score ``reacquire_score_min`` to be
re-acquired; the search gate widens (COASTING) and disappears (LOST), so re-acquisition is left to
appearance.  Bad inputs (no boxes, NaN boxes, a prompt outside the image) give defined results.

Threading: ``predict`` runs at IMU rate on the app's loop thread, ``update`` on the perception
worker; a lock makes each call atomic.  Both are O(N) numpy over the N boxes.

Latency: ``predict`` has usually taken the state PAST a frame's capture time ``t_s`` when its
detections arrive (render/camera + perception time).  The frame is compared and fused at its
own time: the prediction is moved back by the motion the filter predicted since ``t_s`` (kept as
a short history of the predicted displacement) and the chosen box forward by the same amount.
Fusing the stale box into the current state instead makes the velocity state learn the opposite
of the gyro flow (a nose-down pitch then predicts the box moving DOWN while it moves up).
"""

from __future__ import annotations

import collections
import math
import threading

import numpy as np

from companion.frames import PinholeCamera
from companion.messages import Detections, TargetEstimate, TrackState
from companion.tracking.ekf import BoxEkf
from companion.tracking.memory import AppearanceMemory
from companion.tracking.scoring import centre_gate, combined_scores, iou_one_to_many, valid_boxes


def _box_or_none(b) -> np.ndarray | None:
    if b is None:
        return None
    a = np.asarray(b, dtype=float).reshape(-1)
    if a.size != 4 or not np.all(np.isfinite(a)) or a[2] <= 0 or a[3] <= 0:
        return None
    return a


class Tracker:
    """``Tracker(cfg: TrackerConfig, camera: PinholeCamera | None, refiner="auto")``.

    ``refiner="auto"`` builds the profile's template layer (None when it is off).  The layer only
    acts when the caller passes the frame (``select_point/select_box/update(..., image_bgr=...)``).
    """

    def __init__(self, cfg, camera: PinholeCamera | None = None, refiner="auto"):
        self.cfg = cfg
        self.camera = camera
        if isinstance(refiner, str) and refiner == "auto":
            from companion.tracking.template import build_template_layer

            refiner = build_template_layer(cfg)
        self.refiner = refiner
        self._lock = threading.Lock()
        self._reset()

    # ------------------------------------------------------------------ helpers
    def _reset(self) -> None:
        self.ekf = BoxEkf(self.cfg.ekf, self.camera)
        self.memory = AppearanceMemory(self.cfg.memory_alpha)
        self.state = TrackState.IDLE
        self._t: float | None = None
        self._t_update: float | None = None
        self._last_box: np.ndarray | None = None
        self._measured: np.ndarray | None = None
        self._score = 0.0
        self._frame_seq = -1
        self._gyro: np.ndarray | None = None
        self.last_terms: dict = {}
        self._disp = np.zeros(2)  # cumulative predicted (x, y) motion of the box, px
        self._hist: collections.deque = collections.deque(maxlen=1024)  # (t_s, _disp) after each predict

    def _estimate(self, t_s: float | None = None) -> TargetEstimate:
        t = float(t_s if t_s is not None else (self._t if self._t is not None else 0.0))
        if self.state == TrackState.IDLE or not self.ekf.initialised:
            return TargetEstimate(t_s=t, state=TrackState.IDLE, box_xywh_px=np.full(4, np.nan),
                                  velocity_pxps=np.zeros(2))
        since = 0.0 if self._t_update is None or self._t is None else max(0.0, self._t - self._t_update)
        return TargetEstimate(
            t_s=t, state=self.state, box_xywh_px=self.ekf.box, velocity_pxps=self.ekf.velocity,
            score=float(self._score),
            measured_box_xywh_px=None if self._measured is None else self._measured.copy(),
            frame_seq=self._frame_seq, since_update_s=since)

    def _start(self, box: np.ndarray, t_s: float, feature, frame_seq: int, image=None) -> TargetEstimate:
        self.ekf.init(box)
        self.memory.reset(feature)
        self._t = self._t_update = float(t_s)
        self._last_box = box.copy()
        self._measured = box.copy()
        self._frame_seq = int(frame_seq)
        self._score = 0.0
        self.state = TrackState.TRACKING
        if self.refiner is not None and image is not None:
            self.refiner.start(image, box)
        return self._estimate()

    def _advance(self, t_s: float, gyro) -> None:
        if self._t is None or not math.isfinite(t_s):
            return
        dt = t_s - self._t
        if dt > 0:
            before = self.ekf.box[:2]
            self.ekf.predict(dt, gyro)
            self._t = t_s
            self._disp = self._disp + (self.ekf.box[:2] - before)
            self._hist.append((self._t, self._disp.copy()))
        if self.state in (TrackState.TRACKING, TrackState.COASTING) and self._t_update is not None:
            # No association for longer than the timeout (frames stopped, or coasting) = lost.
            if self._t - self._t_update > self.cfg.coast_timeout_s:
                self.state = TrackState.LOST

    def _motion_since(self, t_s: float) -> np.ndarray:
        """(dx, dy) px the filter predicted between ``t_s`` and the state's time (0 if not later)."""
        if self._t is None or not (t_s < self._t) or not self._hist:
            return np.zeros(2)
        newer = None
        for th, dh in reversed(self._hist):
            if th <= t_s:
                if newer is None:
                    return self._disp - dh
                tn, dn = newer
                a = (t_s - th) / (tn - th) if tn > th else 1.0
                return self._disp - (dh + a * (dn - dh))
            newer = (th, dh)
        return self._disp - self._hist[0][1]  # older than the history: as far back as it goes

    # ------------------------------------------------------------------ protocol
    def select_point(self, detections: Detections, x_px: float, y_px: float, image_bgr=None) -> TargetEstimate:
        """Start on the box whose centre is nearest the point (IDLE if none / point outside)."""
        with self._lock:
            self._reset()
            t = float(detections.t_s)
            w, h = detections.image_size_wh_px
            if not (math.isfinite(x_px) and math.isfinite(y_px)) or not (0 <= x_px < w and 0 <= y_px < h):
                return self._estimate(t)
            boxes = np.asarray(detections.boxes_xywh_px, dtype=float).reshape(-1, 4)
            ok = valid_boxes(boxes)
            if not ok.any():
                return self._estimate(t)
            c = boxes[:, :2] + 0.5 * boxes[:, 2:]
            d = np.where(ok, np.hypot(c[:, 0] - x_px, c[:, 1] - y_px), np.inf)
            i = int(np.argmin(d))
            feat = detections.features[i] if detections.features is not None else None
            return self._start(boxes[i].copy(), t, feat, detections.frame_seq, image_bgr)

    def select_box(self, box_xywh_px: np.ndarray, detections: Detections | None = None, image_bgr=None) -> TargetEstimate:
        """Start on a given box; its appearance is the best-overlapping detection's feature."""
        with self._lock:
            self._reset()
            box = _box_or_none(box_xywh_px)
            t = float(detections.t_s) if detections is not None else 0.0
            if box is None:
                return self._estimate(t)
            feat = None
            seq = -1
            if detections is not None:
                seq = detections.frame_seq
                if detections.features is not None and len(detections):
                    ious = iou_one_to_many(box, detections.boxes_xywh_px)
                    j = int(np.argmax(ious))
                    if ious[j] >= 0.3:
                        feat = detections.features[j]
                if detections.target_feature is not None and _box_or_none(detections.mask_box_xywh_px) is not None:
                    if iou_one_to_many(box, detections.mask_box_xywh_px)[0] >= 0.5:
                        feat = detections.target_feature
            return self._start(box, t, feat, seq, image_bgr)

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        with self._lock:
            if self.state == TrackState.IDLE:
                return self._estimate(t_s)
            if gyro_frd_radps is not None:
                g = np.asarray(gyro_frd_radps, dtype=float).reshape(-1)
                self._gyro = g.copy() if g.size == 3 and np.all(np.isfinite(g)) else None
            self._advance(float(t_s), self._gyro if gyro_frd_radps is not None else None)
            return self._estimate(t_s)

    def mask_box(self) -> np.ndarray | None:
        with self._lock:
            if self.state == TrackState.IDLE or not self.ekf.initialised:
                return None
            return self.ekf.box if self.state != TrackState.TRACKING or self._last_box is None else self._last_box.copy()

    def release(self) -> None:
        with self._lock:
            self._reset()

    def update(self, detections: Detections, image_bgr=None) -> TargetEstimate:
        """Associate one frame's detections; ``image_bgr`` feeds the optional template layer."""
        with self._lock:
            if self.state == TrackState.IDLE:
                return self._estimate(detections.t_s)
            cfg = self.cfg
            t = float(detections.t_s)
            self._advance(t, self._gyro)
            lag = self._motion_since(t)  # the state is ahead of this frame: compare and fuse at t
            pred = self.ekf.box
            pred[:2] -= lag
            boxes = np.asarray(detections.boxes_xywh_px, dtype=float).reshape(-1, 4)
            feats = detections.features
            if feats is not None and (np.ndim(feats) != 2 or len(feats) != len(boxes)):
                feats = None
            # Layer 4 (optional): the template's own estimate of the box in this frame.
            tmpl_box, tmpl_conf = None, 0.0
            lam_t = float(getattr(cfg, "lambda_template", 0.0))
            use_tmpl = self.refiner is not None and image_bgr is not None and self.refiner.ready
            if use_tmpl:
                tmpl_box, tmpl_conf = self.refiner.locate(image_bgr, pred if self.state != TrackState.TRACKING or self._last_box is None else self._last_box)
            s, terms = combined_scores(boxes, self._last_box, pred, self.memory.vector, feats,
                                       cfg.lambda_iou, cfg.lambda_ekf, cfg.lambda_map)
            if tmpl_box is not None and lam_t > 0 and len(boxes):
                tt = lam_t * tmpl_conf * iou_one_to_many(tmpl_box, boxes)
                s = s + tt
                terms["template"] = tt
            # Search gate: around the prediction while tracking, wider while coasting, none when lost.
            factor = cfg.gate_centre_factor
            if self.state == TrackState.COASTING:
                factor *= 2.0
            elif self.state == TrackState.LOST:
                factor = 0.0
            gate = centre_gate(boxes, pred, factor) if len(boxes) else np.zeros(0, bool)
            s = np.where(gate, s, -np.inf)
            thr = cfg.accept_score_min if self.state == TrackState.TRACKING else cfg.reacquire_score_min
            best = int(np.argmax(s)) if len(s) else -1
            chosen = None
            if best >= 0 and np.isfinite(s[best]) and s[best] >= thr:
                chosen = boxes[best].copy()
                self._score = float(s[best])
            self.last_terms = {k: (v[best] if best >= 0 and len(v) else 0.0) for k, v in terms.items()}
            from_proposal = chosen is not None
            if use_tmpl:
                chosen = self.refiner.fuse(chosen, tmpl_box, tmpl_conf, self.state == TrackState.TRACKING)
                if chosen is not None and not from_proposal:
                    self._score = float(tmpl_conf)
            if chosen is None:
                if self.state == TrackState.TRACKING:
                    self.state = TrackState.COASTING
                self._advance(t, None)  # applies the timeout
                self._measured = None
                return self._estimate(t)
            # Accepted: EKF update (the box moved forward to the state's time), appearance memory,
            # template learning.
            z = chosen.copy()
            z[:2] += lag
            self.ekf.update(z)
            feat = None
            if from_proposal and feats is not None:
                feat = feats[best]
            mb = _box_or_none(detections.mask_box_xywh_px)
            if detections.target_feature is not None and mb is not None and iou_one_to_many(chosen, mb)[0] >= 0.3:
                feat = detections.target_feature
            self.memory.update(feat)
            if use_tmpl:
                self.refiner.learn(image_bgr, chosen)
            self._last_box = chosen
            self._measured = chosen.copy()
            self._t_update = t
            self._frame_seq = int(detections.frame_seq)
            self.state = TrackState.TRACKING
            return self._estimate(t)
