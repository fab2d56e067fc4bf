"""One evaluation run: every tracker on every sequence, on the same decoded frames.

Protocol (``shared/data/sot/README.md``): each tracker starts from the first annotated box
(0-based pixels, the OTB / UAV123 protocol); ``companion`` does too with ``init="box"``
(``start`` with a ``BoxPrompt``), or with ``init="click"`` from a click at that box's centre (a
``PointPrompt`` on the first frame, as the product starts).  A failure (peer: update() says so; companion: LOST /
IDLE) is the empty box (x, y, 0, 0) at the last reported corner.  A frame is *reported as tracked*
when a peer returns a box, and when companion is TRACKING (its COASTING prediction is scored as a
box but reported as not tracked): the false_tracking / lost_recall metrics.
Real sequences have no gyro: the companion EKF predicts without rate input.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from companion.eval.datasets import Sequence
from companion.eval.metrics import mean_metrics, sequence_metrics
from companion.messages import BoxPrompt, Frame, PointPrompt, TrackState


@dataclass
class TrackerSpec:
    """A named tracker configuration of the run: a peer name, or companion with overrides."""

    label: str
    kind: str  # "companion" or a peer name
    overrides: dict = field(default_factory=dict)  # dotted profile overrides (companion)
    inject_truth: bool = False  # detector cap: the annotated box is added to the proposals
    init: str = "box"  # companion: "box" (the first annotated box) or "click" (its centre)


class _TruthInjector:
    """Wraps a Detector: the annotated box of the current frame joins image 0's proposals."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name + "+truth"
        self.mask_fill_bgr = inner.mask_fill_bgr
        self.truth = None

    def detect(self, images, prior_box_xywh_px=None, need_boxes=None, full_search=False):
        raws = self.inner.detect(images, prior_box_xywh_px=prior_box_xywh_px, need_boxes=need_boxes,
                                 full_search=full_search)
        if self.truth is not None and np.all(np.isfinite(self.truth)):
            r = raws[0]
            r.boxes_xywh_px = np.concatenate([np.asarray(r.boxes_xywh_px, np.float32).reshape(-1, 4),
                                              np.asarray(self.truth, np.float32)[None]], axis=0)
            r.scores = np.concatenate([np.asarray(r.scores, np.float32).reshape(-1), np.ones(1, np.float32)])
            if r.masks is not None:
                r.masks = None
        return raws


class CachingDetector:
    """Wraps a Detector for evaluation only: the same frame is detected by several companion
    configurations (ablation), so the live frame's feature maps are kept per frame, proposals per
    (frame, exact prior box), and the masked copy's maps per (frame, integer mask
    rectangle) cropped to a small window around the mask centre (the only place they are sampled).
    Results are those of the wrapped detector run by that configuration alone: each call takes the
    wrapped detector's own full-search decision (the embedded detector's ``full_search_every``
    schedule and the call's re-detection hint, which the configurations run one after another keep apart)
    and proposals are kept per (frame, prior, full search or not) -- a configuration reusing another
    one's whole-frame proposals on a gate-region frame (or the reverse) is another tracker.  ``key``
    is set by the caller before each frame (the frame index within the sequence); ``clear()``
    between sequences.
    """

    CROP_PX = 96  # half-size of the kept window of the masked maps, in network-input pixels

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.mask_fill_bgr = inner.mask_fill_bgr
        self.key = None
        self.clear()

    def clear(self):
        self._maps, self._props, self._masked = {}, {}, {}

    def _live(self, img, prior, requested: bool):
        k = self.key
        # exact key: the mask box is usually the chosen proposal itself, so configurations that
        # agree on the target share their proposals bit for bit
        prior_r = None if prior is None else np.asarray(prior, np.float32).reshape(4)
        pk = None if prior_r is None else prior_r.tobytes()
        split = all(hasattr(self.inner, a) for a in ("_take_full", "_propose", "maps_for"))
        full = self.inner._take_full(prior_r is not None, requested) if split else True  # counted as detect() counts it
        if k in self._maps and (k, pk, full) in self._props:
            return self._maps[k], self._props[(k, pk, full)]
        if split:  # what detect() computes, in its two halves
            if k not in self._maps:
                self._maps[k] = self.inner.maps_for([img])[0]
            b, sc, pri = self.inner._propose(img, prior_r, full)
            props = (b, sc, pri, None)
        else:
            r = self.inner.detect([img], prior_box_xywh_px=prior_r, need_boxes=[True], full_search=requested)[0]
            self._maps[k] = r.maps
            props = (r.boxes_xywh_px, r.scores, r.priority, r.masks)
        self._props[(k, pk, full)] = props
        return self._maps[k], props

    def _masked_maps(self, img, prior):
        from companion.perception.base import FeatureMaps

        x, y, w, h = np.asarray(prior, float)
        mk = (self.key, int(np.floor(x)), int(np.floor(y)), int(np.ceil(x + w)), int(np.ceil(y + h)))
        if mk in self._masked:
            return self._masked[mk]
        fm = self.inner.maps_for([img])[0] if hasattr(self.inner, "maps_for") else \
            self.inner.detect([img], need_boxes=[False])[0].maps
        # keep a window around the mask centre; crop origin on a multiple of the largest stride
        smax = max(fm.strides)
        cx = (x + w / 2) * fm.scale_xy[0] + fm.offset_xy[0]
        cy = (y + h / 2) * fm.scale_xy[1] + fm.offset_xy[1]
        x0 = max(0, int((cx - self.CROP_PX) // smax) * smax)
        y0 = max(0, int((cy - self.CROP_PX) // smax) * smax)
        x1, y1 = int(cx + self.CROP_PX), int(cy + self.CROP_PX)
        maps = [m[:, y0 // s: max(y0 // s + 1, -(-y1 // s)), x0 // s: max(x0 // s + 1, -(-x1 // s))].clone()
                for m, s in zip(fm.maps, fm.strides)]
        out = FeatureMaps(maps=maps, scale_xy=fm.scale_xy, offset_xy=(fm.offset_xy[0] - x0, fm.offset_xy[1] - y0),
                          strides=fm.strides)
        self._masked[mk] = out
        return out

    def detect(self, images, prior_box_xywh_px=None, need_boxes=None, full_search=False):
        from companion.perception.base import RawDetections

        maps, (b, sc, pri, masks) = self._live(images[0], prior_box_xywh_px, full_search)
        out = [RawDetections(boxes_xywh_px=b, scores=sc, maps=maps, masks=masks, priority=pri)]
        for im in images[1:]:
            out.append(RawDetections(boxes_xywh_px=np.zeros((0, 4), np.float32), scores=np.zeros(0, np.float32),
                                     maps=self._masked_maps(im, prior_box_xywh_px)))
        return out


class CompanionAdapter:
    """The product pipeline (perception + Tracker) behind the peers' init / track interface."""

    def __init__(self, profile, perception, inject_truth: bool = False, init: str = "box"):
        from companion.tracking import Tracker
        from companion.tracking.template import build_template_layer

        self.profile = profile
        self.perception = perception
        self.injector = None
        if inject_truth:
            det = getattr(perception, "detector", None)
            if det is None:
                raise RuntimeError("detector cap needs a perception with a .detector")
            self.injector = _TruthInjector(det)
            perception.detector = self.injector
        self.tracker = Tracker(profile.tracker, None, refiner=build_template_layer(profile.tracker))
        if init not in ("box", "click"):
            raise ValueError(f"init must be 'box' or 'click', not {init!r}")
        self.init_mode = init
        self.seq = 0
        self._mask, self._full = None, False  # the last estimate's hints for the detector
        self.states: list[str] = []

    def _process(self, image, t_s, truth, mask, full_search=False):
        if self.injector is not None:
            self.injector.truth = truth
        cache = self.injector.inner if self.injector is not None else getattr(self.perception, "detector", None)
        if isinstance(cache, CachingDetector):
            cache.key = self.seq
        frame = Frame(t_s=t_s, seq=self.seq, image_bgr=image)
        self.seq += 1
        return self.perception.process(frame, mask, full_search=full_search)

    def init(self, image, box_xywh, t_s=0.0, truth=None):
        self.tracker.release()
        self.seq = 0
        self._mask, self._full = None, False
        det = self._process(image, t_s, truth if truth is not None else box_xywh, None)
        c = np.asarray(box_xywh, float)
        if self.init_mode == "box":
            est = self.tracker.start(image, det, BoxPrompt(c))
        else:
            est = self.tracker.start(image, det, PointPrompt(c[0] + c[2] / 2, c[1] + c[3] / 2))
        self._mask, self._full = est.mask_box_xywh_px, est.full_search
        self.states.append(est.state.value)
        if est.state == TrackState.IDLE:
            return None
        return est.measured_box_xywh_px

    def track(self, image, t_s=0.0, truth=None):
        # the last estimate's re-detection hint goes with this frame, as in the app's perception stage
        det = self._process(image, t_s, truth, self._mask, self._full)
        est = self.tracker.update(image, det)
        self._mask, self._full = est.mask_box_xywh_px, est.full_search
        self.states.append(est.state.value)
        if est.state == TrackState.TRACKING and est.measured_box_xywh_px is not None:
            return est.measured_box_xywh_px
        if est.state == TrackState.COASTING:
            return est.box_xywh_px
        return None

    def close(self):
        if self.injector is not None:
            self.perception.detector = self.injector.inner


def run_tracker_on_sequence(adapter, seq: Sequence, images: list[np.ndarray], decode_s: float, progress=None) -> dict:
    n = len(images)
    preds = np.zeros((n, 4))
    failed = np.zeros(n, bool)
    t_track = 0.0
    last = seq.gt_xywh[0].copy()
    for i in range(n):
        t_s = i / seq.fps
        t0 = time.perf_counter()
        if i == 0:
            if isinstance(adapter, CompanionAdapter):
                b = adapter.init(images[0], seq.gt_xywh[0], t_s, seq.gt_xywh[0])
            else:
                b = adapter.init(images[0], seq.gt_xywh[0])
        else:
            b = adapter.track(images[i], t_s, seq.gt_xywh[i]) if isinstance(adapter, CompanionAdapter) else adapter.track(images[i])
        t_track += time.perf_counter() - t0
        if b is None or not np.all(np.isfinite(b)):
            preds[i] = [last[0], last[1], 0.0, 0.0]
            failed[i] = True
        else:
            preds[i] = b
            last = np.asarray(b, float)
        if progress is not None:
            progress.update(1)
    reported = ~failed
    if isinstance(adapter, CompanionAdapter):
        reported = np.array([s == TrackState.TRACKING.value for s in adapter.states[-n:]], bool)
    m = sequence_metrics(preds, seq.gt_xywh, failed, track_s=t_track, decode_s=decode_s, reported=reported)
    m["boxes"] = preds.tolist()
    m["failed"] = failed.astype(int).tolist()
    if isinstance(adapter, CompanionAdapter):
        m["states"] = {s: adapter.states.count(s) for s in set(adapter.states)}
        m["reported"] = reported.astype(int).tolist()
    return m


def summarise(results: dict[str, dict[str, dict]]) -> dict:
    """{seq: {tracker: metrics}} -> the metrics.json structure (boxes dropped from the mean)."""
    trackers: list[str] = []
    for per in results.values():
        for t in per:
            if t not in trackers:
                trackers.append(t)
    mean = {t: mean_metrics([per[t] for per in results.values() if t in per]) for t in trackers}
    return {"sequences": results, "mean": mean}
