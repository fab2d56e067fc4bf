"""The decisions of the multi-layered single-target tracker (method.md section 2): plain
synchronous code, no threads and no locks -- :class:`companion.tracking.tracker.Tracker` is the
one wrapper that owns those and calls these methods, each one phase of a call.

Layers: (1) IOU with the last chosen box, (2) IOU with the EKF prediction, (3) cosine similarity to
the appearance memory, and beyond the paper (4) an optional pixel template layer (``refiner``, see
``companion.tracking.template``) that scores boxes by IOU with its own estimate and refines the
chosen, loose proposal.  Every layer is switched by its weight in the profile (0 = off).

States (``TrackState``): IDLE (no target) -> TRACKING (a box accepted this frame) -> COASTING (no
box scored ``accept_score_min``; the EKF prediction is reported) -> LOST (coasting longer than
``coast_timeout_s``).  While COASTING or LOST a box must score ``reacquire_score_min`` to be
re-acquired; there is no search gate (re-acquisition is left to the scores, appearance
dominating).  Bad inputs (no boxes, NaN boxes, a prompt outside the image) give defined results.

The phases (the wrapper's ``update`` = :meth:`TrackerCore._snapshot` -> the pixel work of
``companion.tracking.pixels`` -> :meth:`TrackerCore._commit`; ``start`` = the click search ->
``_select_point`` / ``_select_box`` -> :meth:`TrackerCore._start_layers`; ``predict`` =
:meth:`TrackerCore._predict`; ``release`` = :meth:`TrackerCore._reset`).  The filter state
(``ekf``, ``state``, ``_t``...) is what snapshot / select / predict / commit read and write; the
pixel layers' state (``refiner``, ``learned``, ``colour``) is what the pixel work and
``_start_layers`` do.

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

import numpy as np

from companion.frames import PinholeCamera
from companion.messages import Detections, TargetEstimate, TrackState
from companion.tracking.choice import Choice
from companion.tracking.colour import ColourIdentity
from companion.tracking.ekf import BoxEkf
from companion.tracking.memory import AppearanceMemory
from companion.tracking.pixels import PixelWork, PixelSnapshot
from companion.tracking.scoring import box_or_none, combined_scores, iou_one_to_many


class TrackerCore(Choice, PixelWork):
    """The tracker's decisions, ``TrackerCore(cfg, camera, refiner, learned)`` (the layers built
    by the caller: :class:`companion.tracking.tracker.Tracker` builds the profile's)."""

    def __init__(self, cfg, camera: PinholeCamera | None, refiner, learned):
        self.cfg = cfg
        self.camera = camera
        self.refiner = refiner  # the template layer or None
        self.learned = learned  # the learned-online layer (DeepDcf) or None
        ratio = float(getattr(cfg, "colour_ratio_min", 0.0))
        self.colour = ColourIdentity(ratio) if ratio > 0 else None  # the colour identity layer or None
        self._gyro_seen = False  # any finite gyro sample yet (platform property: kept across targets)
        self._reset()

    # ------------------------------------------------------------------ helpers
    def _reset(self) -> None:
        """No target (release; the first step of a start)."""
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
        self._unsupported = False  # template-led: the last frame chose no proposal (Choice._choose)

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
            frame_seq=self._frame_seq, since_update_s=since, mask_box_xywh_px=self._mask(),
            full_search=self.state in (TrackState.COASTING, TrackState.LOST))

    def _mask(self) -> np.ndarray | None:
        """The re-feed's mask box: the last chosen box while TRACKING, else the prediction."""
        if self.state == TrackState.IDLE or not self.ekf.initialised:
            return None
        return self.ekf.box if self.state != TrackState.TRACKING or self._last_box is None else self._last_box.copy()

    def _start(self, box: np.ndarray, t_s: float, feature, frame_seq: int) -> TargetEstimate:
        self.ekf.init(box)
        self.memory.reset(feature)
        self._t = self._t_update = float(t_s)
        self._last_box = box.copy()
        self._measured = box.copy()
        self._frame_seq = int(frame_seq)
        self._score = 0.0
        self.state = TrackState.TRACKING
        return self._estimate()

    def _start_layers(self, image, box) -> None:
        """The pixel layers' (slow) initialisation on ``image`` at ``box`` (each only reset when
        either is None)."""
        if self.colour is not None:
            self.colour.reset()
            if image is not None and box is not None:
                self.colour.start(image, box)
        if self.learned is not None:
            self.learned.reset()  # never locate with the previous target's model
            if image is not None and box is not None:
                self.learned.start(image, box)
        if self.refiner is None:
            return
        self.refiner.ready = False
        if image is not None and box is not None:
            self.refiner.start(image, box)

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

    def _select_point(self, detections, start):
        """Start on the click search's result ``start``.  -> (estimate, the box the layers start on or None)."""
        self._reset()
        t = float(detections.t_s)
        box = box_or_none(start.box_xywh_px)
        if box is None:
            return self._estimate(t), None
        i = start.detection_index
        feats = detections.features
        if i >= 0 and feats is not None and i < len(feats):
            feat = feats[i]
        else:  # a box of the local search: the appearance of the detection that covers it, if any
            feat = self._feature_for(box, detections)
        return self._start(box, t, feat, detections.frame_seq), box

    def _select_box(self, box_xywh_px, detections):
        """Start on the given box.  -> (estimate, the box the layers start on or None)."""
        self._reset()
        box = box_or_none(box_xywh_px)
        t = float(detections.t_s) if detections is not None else 0.0
        if box is None:
            return self._estimate(t), None
        seq = -1 if detections is None else detections.frame_seq
        return self._start(box, t, self._feature_for(box, detections), seq), box

    @staticmethod
    def _feature_for(box, detections):
        """The start appearance of ``box``: the best-overlapping detection's feature (IoU >= 0.3),
        or the masked re-feed's when its mask box is this box."""
        feat = None
        if detections is None:
            return None
        if detections.features is not None and len(detections):
            ious = iou_one_to_many(box, detections.boxes_xywh_px)
            j = int(np.argmax(ious))
            if ious[j] >= 0.3:
                feat = detections.features[j]
        if detections.target_feature is not None and box_or_none(detections.mask_box_xywh_px) is not None:
            if iou_one_to_many(box, detections.mask_box_xywh_px)[0] >= 0.5:
                feat = detections.target_feature
        return feat

    def _predict(self, t_s: float, gyro_frd_radps) -> TargetEstimate:
        """The state moved on to ``t_s`` with the body rates (None: the last ones are not used)."""
        if self.state != TrackState.IDLE:
            if gyro_frd_radps is not None:
                g = np.asarray(gyro_frd_radps, dtype=float).reshape(-1)
                self._gyro = g.copy() if g.size == 3 and np.all(np.isfinite(g)) else None
                self._gyro_seen = self._gyro_seen or self._gyro is not None
            self._advance(float(t_s), self._gyro if gyro_frd_radps is not None else None)
        return self._estimate(t_s)

    def _snapshot(self, t: float, image_bgr) -> PixelSnapshot:
        """Phase 1 of an update: which pixel layers run on this frame and their priors.  No
        _advance here: phase 1 only reads the state (the commit advances it), so the state changes
        only where the wrapper stamps a call's ``call_seq``, and a replay re-issuing the recorded
        calls in that order integrates the filter over the same steps."""
        use_tmpl = self.refiner is not None and image_bgr is not None and self.refiner.ready
        use_dcf = self.learned is not None and image_bgr is not None and self.learned.ready
        if self.state != TrackState.TRACKING or self._last_box is None:
            prior = self.ekf.box
            prior[:2] -= self._motion_since(t)
        else:
            prior = self._last_box.copy()
        # the learned layer looks where the filter predicts the target, at the prior's size
        dcf_prior = prior.copy()
        p = self.ekf.box
        ahead = max(0.0, t - self._t) if self._t is not None else 0.0  # no predict since (video)
        dcf_prior[:2] = p[:2] - self._motion_since(t) + self.ekf.velocity * ahead + p[2:] / 2 - prior[2:] / 2
        return PixelSnapshot(use_tmpl, use_dcf, prior, dcf_prior)

    def _follow(self, chosen: np.ndarray, lag: np.ndarray) -> None:
        """The estimate takes ``chosen`` (this frame's box, moved forward by ``lag`` to the state's
        time) and it becomes the last box the lambda_iou term compares with."""
        z = chosen.copy()
        z[:2] += lag
        self.ekf.update(z)
        self._last_box = chosen

    def _scores(self, boxes, feats, pred, tmpl_box, tmpl_conf: float):
        """The proposals' combined score (IOU with the last box and the prediction ``pred``,
        appearance, + the template layer's vote).  -> (scores, terms)."""
        cfg = self.cfg
        lam_t = float(getattr(cfg, "lambda_template", 0.0))
        lam_ekf = cfg.lambda_ekf
        if not self._gyro_seen and getattr(cfg, "lambda_ekf_no_gyro", None) is not None:
            lam_ekf = cfg.lambda_ekf_no_gyro
        s, terms = combined_scores(boxes, self._last_box, pred, self.memory.vector, feats,
                                   cfg.lambda_iou, lam_ekf, cfg.lambda_map)
        if tmpl_box is not None and lam_t > 0 and len(boxes):
            tt = lam_t * tmpl_conf * iou_one_to_many(tmpl_box, boxes)
            s = s + tt
            terms["template"] = tt
        return s, terms

    def _commit(self, detections: Detections, t: float, tmpl_box, tmpl_conf: float, use_tmpl: bool, dcf_res=None,
                image_bgr=None):
        """Phase 3 of an update: score, choose, fuse; returns (estimate, box for the layers to learn)."""
        self._advance(t, self._gyro)
        lag = self._motion_since(t)  # the state is ahead of this frame: compare and fuse at t
        pred = self.ekf.box
        pred[:2] -= lag
        boxes = np.asarray(detections.boxes_xywh_px, dtype=float).reshape(-1, 4)
        feats = detections.features
        if feats is not None and (np.ndim(feats) != 2 or len(feats) != len(boxes)):
            feats = None
        s, terms = self._scores(boxes, feats, pred, tmpl_box, tmpl_conf)
        confirmed = True
        if dcf_res is not None:
            chosen, best, from_proposal, confirmed = self._choose_learned(boxes, s, terms, dcf_res, tmpl_box,
                                                                          tmpl_conf, use_tmpl)
        else:
            chosen, best, from_proposal = self._choose(boxes, s, terms, tmpl_box, tmpl_conf, use_tmpl)
        coeff, colour_ok = None, True
        if chosen is not None and self.colour is not None:
            # the colour identity layer vetoes a box whose colours are not the target's (the layers
            # that follow it drift together onto a look-alike; a veto is an unconfirmed box)
            colour_ok, coeff = self.colour.check(image_bgr, chosen)
            confirmed = confirmed and colour_ok
        if chosen is not None and not confirmed:
            # a box the learned or the colour layer does not confirm: the state says COASTING (no
            # measurement, no appearance or filter learning, the coast timeout runs on).  The estimate
            # follows it only when its colours are the target's (the filter alone is often blind on
            # the target: a growing car, a turning rider); a box of other colours is an occluder or a
            # neighbour, and following it ratchets the estimate (and the lambda_iou / lambda_ekf terms)
            # away from where the target reappears: the estimate coasts on the filter's motion instead.
            if colour_ok:
                self._follow(chosen, lag)
            if self.state == TrackState.TRACKING:
                self.state = TrackState.COASTING
            self._advance(t, None)
            self._measured = None
            return self._estimate(t), None  # the layers learn only what the filter confirmed as the target
        if chosen is None:
            if self.state == TrackState.TRACKING:
                self.state = TrackState.COASTING
            self._advance(t, None)  # applies the timeout
            self._measured = None
            return self._estimate(t), None
        # Accepted: EKF update, appearance memory.
        self._follow(chosen, lag)
        feat = None
        if from_proposal and feats is not None:
            feat = feats[best]
        mb = box_or_none(detections.mask_box_xywh_px)
        if detections.target_feature is not None and mb is not None and iou_one_to_many(chosen, mb)[0] >= 0.3:
            feat = detections.target_feature
        self.memory.update(feat)
        if self.colour is not None:
            self.colour.learn(coeff)
        self._measured = chosen.copy()
        self._t_update = t
        self._frame_seq = int(detections.frame_seq)
        self.state = TrackState.TRACKING
        return self._estimate(t), (chosen.copy() if use_tmpl or dcf_res is not None else None)
