"""The multi-layered single-target tracker (method.md section 2), implementing
:class:`companion.protocols.TargetTracker`.

Layers: (1) IOU with the last chosen box, (2) IOU with the EKF prediction, (3) cosine similarity to
the appearance memory, and beyond the paper (4) an optional pixel template layer (``refiner``, see
``companion.tracking.template``) that scores boxes by IOU with its own estimate and refines the
chosen, loose proposal.  Every layer is switched by its weight in the profile (0 = off).

States (``TrackState``): IDLE (no target) -> TRACKING (a box accepted this frame) -> COASTING (no
box scored ``accept_score_min``; the EKF prediction is reported) -> LOST (coasting longer than
``coast_timeout_s``).  While COASTING or LOST a box must score ``reacquire_score_min`` to be
re-acquired; there is no search gate (re-acquisition is left to the scores, appearance
dominating).  Bad inputs (no boxes, NaN boxes, a prompt outside the image) give defined results.

Threading: ``predict`` runs at IMU rate on the app's loop thread, ``update`` on the perception
worker.  The state lock is held only for sub-millisecond sections: ``update`` is two-phase -- a
short locked snapshot (advance to the frame's time, the prior box), the heavy pixel work of the
template layer (CSRT / NCC locate, learn, start) with the state lock RELEASED (serialised by a
second lock, ``_pix_lock``, that ``predict`` never takes), then a short locked commit
(association + EKF update, recomputed from the state as it is then, so predicts that ran
meanwhile are accounted for by the lag below).  A ``start``/``release`` during the pixel work
drops that update's commit.  ``concurrent_predict = True`` tells the app it need not hold its own
lock around ``update`` (it would stall the IMU-rate ``predict`` again).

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
from companion.messages import BoxPrompt, Detections, PointPrompt, TargetEstimate, TrackerPrompt, TrackState
from companion.tracking.choice import Choice
from companion.tracking.click import click_start
from companion.tracking.colour import ColourIdentity
from companion.tracking.ekf import BoxEkf
from companion.tracking.memory import AppearanceMemory
from companion.tracking.pixels import PixelPhase, PixelSnapshot
from companion.tracking.scoring import box_or_none, combined_scores, iou_one_to_many, valid_boxes


class Tracker(Choice, PixelPhase):
    """``Tracker(cfg: TrackerConfig, camera: PinholeCamera | None, refiner="auto", learned="auto")``.

    ``refiner="auto"`` builds the profile's template layer (None when it is off), ``learned="auto"``
    its learned-online layer (``lambda_dcf > 0``).  Both only act on frames whose image the caller
    passes (``start(image_bgr, detections, prompt)`` / ``update(image_bgr, detections)``, not None).
    """

    concurrent_predict = True  # predict() never waits for the pixel work of update()/start()

    def __init__(self, cfg, camera: PinholeCamera | None = None, refiner="auto", learned="auto"):
        self.cfg = cfg
        self.camera = camera
        if isinstance(refiner, str) and refiner == "auto":
            from companion.tracking.template import build_template_layer

            refiner = build_template_layer(cfg)
        self.refiner = refiner
        if isinstance(learned, str) and learned == "auto":
            learned = None
            if getattr(cfg, "lambda_dcf", 0.0) > 0:
                from companion.tracking.learned import DeepDcf

                learned = DeepDcf()
        self.learned = learned  # the learned-online layer (DeepDcf) or None
        ratio = float(getattr(cfg, "colour_ratio_min", 0.0))
        self.colour = ColourIdentity(ratio) if ratio > 0 else None  # the colour identity layer or None
        self._lock = threading.Lock()  # the filter state: held for sub-ms sections only
        # Called under the state lock at the instant each call takes effect, as
        # ``call_hook(op, estimate, **args)``: a recorder sees the calls in the order in which they
        # changed the state (predict may run during an update's unlocked pixel phase).
        self.call_hook = None
        self._pix_lock = threading.Lock()  # the template layer's pixel work; order: _pix_lock -> _lock
        self._gen = 0  # bumped by every reset: an update that straddles a start/release is dropped
        self._gyro_seen = False  # any finite gyro sample yet (platform property: kept across targets)
        self._pending_learn = None  # (gen, image, box, confirmed) the layers learn before the next locate
        self._reset()

    # ------------------------------------------------------------------ helpers
    def _reset(self) -> None:
        self._gen = getattr(self, "_gen", 0) + 1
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

    def _start_refiner(self, image, box, gen: int) -> None:
        """Outside the state lock, under ``_pix_lock``: the template layer's (slow) initialisation."""
        self._pending_learn = None
        if self.colour is not None:
            self.colour.reset()
            if image is not None and box is not None and gen == self._gen:
                self.colour.start(image, box)
        if self.learned is not None:
            self.learned.reset()  # never locate with the previous target's model
            if image is not None and box is not None and gen == self._gen:
                self.learned.start(image, box)
        if self.refiner is None:
            return
        self.refiner.ready = False
        if image is not None and box is not None and gen == self._gen:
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

    # ------------------------------------------------------------------ protocol
    def start(self, image_bgr, detections: Detections | None, prompt: TrackerPrompt) -> TargetEstimate:
        """Start on a new target (``TargetTracker.start``).  ``PointPrompt``: the object under the
        point (:func:`companion.tracking.click.click_start`: a proposal that contains it at a
        plausible scale, else a native-resolution local search of ``image_bgr``; the box contains
        the click), IDLE if the point is outside / nothing found.  ``BoxPrompt``: the given box; its
        appearance is the best-overlapping detection's feature.  The pixel layers start on
        ``image_bgr`` (none when it is None).  Recorded by ``call_hook`` as ``select_point`` /
        ``select_box`` (the names recordings have always used)."""
        if isinstance(prompt, PointPrompt):
            return self._start_point(image_bgr, detections, prompt.x_px, prompt.y_px)
        if isinstance(prompt, BoxPrompt):
            return self._start_box(image_bgr, detections, prompt.box_xywh_px)
        raise TypeError(f"not a tracker prompt: {prompt!r} (expected PointPrompt or BoxPrompt)")

    def _start_point(self, image_bgr, detections: Detections, x_px: float, y_px: float) -> TargetEstimate:
        with self._pix_lock:
            # the click search is pixel work (local proposals at native resolution): state lock free
            start = click_start(image_bgr, detections, x_px, y_px)
            with self._lock:
                est, box, gen = self._select_point(detections, start)
                self._hook("select_point", est, detections=detections, x_px=x_px, y_px=y_px, img=image_bgr is not None)
            self._start_refiner(image_bgr, box, gen)
            return est

    def _select_point(self, detections, start):
        self._reset()
        t = float(detections.t_s)
        box = box_or_none(start.box_xywh_px)
        if box is None:
            return self._estimate(t), None, self._gen
        i = start.detection_index
        feats = detections.features
        if i >= 0 and feats is not None and i < len(feats):
            feat = feats[i]
        else:  # a box of the local search: the appearance of the detection that covers it, if any
            feat = self._feature_for(box, detections)
        return self._start(box, t, feat, detections.frame_seq), box, self._gen

    def _start_box(self, image_bgr, detections: Detections | None, box_xywh_px) -> TargetEstimate:
        with self._pix_lock:
            with self._lock:
                est, box, gen = self._select_box(box_xywh_px, detections)
                self._hook("select_box", est, box_xywh_px=box_xywh_px, detections=detections, img=image_bgr is not None)
            self._start_refiner(image_bgr, box, gen)
            return est

    def _select_box(self, box_xywh_px, detections):
        self._reset()
        box = box_or_none(box_xywh_px)
        t = float(detections.t_s) if detections is not None else 0.0
        if box is None:
            return self._estimate(t), None, self._gen
        seq = -1 if detections is None else detections.frame_seq
        return self._start(box, t, self._feature_for(box, detections), seq), box, self._gen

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

    def _hook(self, op: str, est: TargetEstimate, **args) -> None:
        if self.call_hook is not None:
            self.call_hook(op, est, **args)

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        with self._lock:
            if self.state != TrackState.IDLE:
                if gyro_frd_radps is not None:
                    g = np.asarray(gyro_frd_radps, dtype=float).reshape(-1)
                    self._gyro = g.copy() if g.size == 3 and np.all(np.isfinite(g)) else None
                    self._gyro_seen = self._gyro_seen or self._gyro is not None
                self._advance(float(t_s), self._gyro if gyro_frd_radps is not None else None)
            est = self._estimate(t_s)
            self._hook("predict", est, t_s=t_s, gyro_frd_radps=gyro_frd_radps)
            return est

    def mask_box(self) -> np.ndarray | None:
        """The mask box of the estimate the state gives now (tools; the app reads the estimate's)."""
        with self._lock:
            return self._mask()

    def release(self) -> None:
        with self._lock:
            self._reset()
            if self.call_hook is not None:
                self.call_hook("release", None)

    def update(self, image_bgr, detections: Detections) -> TargetEstimate:
        """Associate one frame's detections; ``image_bgr`` (the same frame's, or None) feeds the
        pixel layers (template, learned, colour).

        Two-phase (see the module docstring): the template layer's pixel work runs with the state
        lock released, so ``predict`` keeps running at IMU rate meanwhile."""
        with self._pix_lock:
            t = float(detections.t_s)
            with self._lock:  # phase 1: snapshot
                if self.state == TrackState.IDLE:
                    est = self._estimate(t)
                    self._hook("update", est, detections=detections, img=image_bgr is not None)
                    return est
                snap = self._snapshot(t, image_bgr)
            # Phase 2, unlocked: the pixel layers (companion/tracking/pixels.py; the template's part
            # done already when prepare() ran on this image while the detector did)
            image_bgr, tmpl_box, tmpl_conf, dcf_res, snap = self._pixel_phase(image_bgr, snap)
            gen, use_tmpl = snap.gen, snap.use_tmpl
            with self._lock:  # phase 3: association + EKF update, atomic
                if gen != self._gen or self.state == TrackState.IDLE:
                    est = self._estimate(t)  # released / re-selected meanwhile: drop this frame
                else:
                    est, learn_box = self._commit(detections, t, tmpl_box, tmpl_conf, use_tmpl, dcf_res, image_bgr)
                    if learn_box is not None:  # learnt at the start of the next update (or never, on a reset)
                        self._pending_learn = (gen, image_bgr if use_tmpl else None, learn_box,
                                               est.state == TrackState.TRACKING)
                self._hook("update", est, detections=detections, img=image_bgr is not None)
            return est

    def _snapshot(self, t: float, image_bgr) -> PixelSnapshot:
        """Phase 1, under the state lock: which pixel layers run on this frame and their priors.  No
        _advance here: phase 1 only reads the state (the commit advances it), so the state changes
        exactly where the call hook records them and a replay re-issuing the recorded calls
        integrates the filter over the same steps."""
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
        return PixelSnapshot(self._gen, use_tmpl, use_dcf, prior, dcf_prior)

    def _follow(self, chosen: np.ndarray, lag: np.ndarray) -> None:
        """The estimate takes ``chosen`` (this frame's box, moved forward by ``lag`` to the state's
        time) and it becomes the last box the lambda_iou term compares with."""
        z = chosen.copy()
        z[:2] += lag
        self.ekf.update(z)
        self._last_box = chosen

    def _commit(self, detections: Detections, t: float, tmpl_box, tmpl_conf: float, use_tmpl: bool, dcf_res=None,
                image_bgr=None):
        """Under the state lock: score, choose, fuse; returns (estimate, box for the layers to learn)."""
        cfg = self.cfg
        self._advance(t, self._gyro)
        lag = self._motion_since(t)  # the state is ahead of this frame: compare and fuse at t
        pred = self.ekf.box
        pred[:2] -= lag
        boxes = np.asarray(detections.boxes_xywh_px, dtype=float).reshape(-1, 4)
        feats = detections.features
        if feats is not None and (np.ndim(feats) != 2 or len(feats) != len(boxes)):
            feats = None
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
