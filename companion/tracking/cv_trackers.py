"""The template layer's OpenCV-tracker backends (``companion.tracking.template``): CSRT with its
box's scale found from the pixels (:class:`CsrtTemplate`), and the user's NanoTrack V2 behind
``cv2.TrackerNano`` (:class:`NanoTemplate`, built by :func:`nanotrack_factory`)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np

from companion.tracking.template_base import TemplateError, _gray, _iou, _Layer, _scaled


class _TrackerLayer(_Layer):
    """An OpenCV tracker (``factory()``) behind the layer: CSRT, NanoTrack.  Re-initialised on the
    fused box when its own box disagrees with it (IOU below ``template_fuse_min_iou``)."""

    prior_free = True  # locate() tracks from its own state: the prior box is not read (Tracker.prepare)
    # A box longer than this many times its width (or wider than tall) is refused: no target of
    # ours is, and OpenCV's CSRT segfaults in its first update after an init on one of ~40:1
    # (3 x 144 px, 10 x 420 px; OpenCV 4.x) -- the process dies, in flight the app with it.
    MAX_ASPECT = 20.0

    def __init__(self, cfg, factory):
        super().__init__(cfg)
        self._factory = factory
        self._t = None
        self._last = None  # the layer's box
        self._own = None

    def _init(self, image, box) -> bool:
        b = np.asarray(box, float)
        H, W = image.shape[:2]
        x0, y0 = max(0, int(round(b[0]))), max(0, int(round(b[1])))
        x1, y1 = min(W, int(round(b[0] + b[2]))), min(H, int(round(b[1] + b[3])))
        if x1 - x0 < 2 or y1 - y0 < 2 or max(x1 - x0, y1 - y0) > self.MAX_ASPECT * min(x1 - x0, y1 - y0):
            return False
        t = self._factory()
        try:
            t.init(image, (x0, y0, x1 - x0, y1 - y0))
        except cv2.error:
            # OpenCV refuses some boxes its size checks pass (CSRT: 2 x 3 px at the frame's corner,
            # its padding is empty): no start there, and the tracker the layer had stays
            return False
        self._t = t
        self._last = np.array([x0, y0, x1 - x0, y1 - y0], float)
        self.ready = True
        return True

    def start(self, image, box):
        self.ready = False
        self._init(image, box)

    def locate(self, image, prior_box):
        try:
            ok, b = self._t.update(image)
        except cv2.error:  # a failed update is a lost target for this frame, not a failed tracker
            return None, 0.0
        if not ok:
            return None, 0.0
        self._own = np.asarray(b, float)  # the tracker's own box
        self._last = self._box(image, self._own)
        return self._last.copy(), self._confidence()

    def _box(self, image, own) -> np.ndarray:
        """The layer's box from the tracker's own box ``own`` on ``image``."""
        return own

    def _confidence(self) -> float:
        return 1.0  # CSRT reports success or failure only

    def learn(self, image, box) -> bool:
        """-> whether the tracker was restarted on ``box``."""
        if _iou(self._last, box) < self.cfg.template_fuse_min_iou:  # it lost the target: restart it there
            return self._init(image, box)
        return False


class CsrtTemplate(_TrackerLayer):
    """OpenCV's CSRT behind the template layer, the scale of its box found from the pixels.

    CSRT places the target well but its own scale search does not follow a target whose size and
    looks change together (BMX3: the rider shrinks 222 -> 54 px while turning, CSRT's box stays up
    to 2.2x too large).  So the layer's box is CSRT's box scaled about its centre by ``exp(g)``: on
    every frame a grey template of the layer's box and its surround (``CONTEXT`` box sizes, at
    ``SIDE`` px per box side of equal area, learned at ``template_learn_rate`` from the layer's own
    box) is compared (NCC) with the patches at CSRT's centre at the sizes ``exp(g + k ln
    SCALE_STEP)``, k = -2..2, and g moves to the best one (a parabola through the peak and its
    neighbours gives the sub-step; at most 4 % a frame).  The surround and the area-sized template
    are what keep the scale off a part: a box-only template 32 px on its long side (5 px wide on the
    simulator's walker) matched as well a little smaller on the walker's plain interior, its box
    shrank to 0.6 of the walker and the drone closed in (orbit seed 1).  The
    proposals' sizes do not move g: measured from them (not landed, 4f2953a) the scaled box agreed
    with ever larger proposals, whose sizes raised the scale (Jogging-1: 2.9x the jogger, a box
    around both joggers).  An agreeing proposal is blended with the layer's box (``_Layer.fuse``).
    A re-initialisation starts g and the template again.

    g is never above 0: the pixels shrink CSRT's box, never grow it.  A box too large is the one
    the proposals follow: an agreeing proposal is completed to the template's box
    (``scoring.gather_parts``), so a CSRT box that lags a receding target grows the estimate to
    ~1.5x the target (simulator park-run / light seed 9); a box too small only leaves a part
    uncompleted, and the proposals' blend and CSRT's restart still grow it.  And the learned
    template drifts upwards on an articulated target, where CSRT's own scale holds (Jogging-1:
    CSRT 1.0x the jogger, the scaled box 2.8x after 200 frames)."""

    SIDE = 32  # the scale template's side at the box's area, sqrt(w h) (px): a thin walker keeps its width
    CONTEXT = 1.5  # the compared patches span 1.5 box sizes about the centre: the target's edges are in them
    SCALE_STEP = 1.02  # between the compared sizes (CSRT's own scale step)
    SCALE_STEPS = (-2, -1, 0, 1, 2)

    def __init__(self, cfg, factory):
        super().__init__(cfg, factory)
        self._change = 0.0  # g: the log size correction of CSRT's box
        self._tmpl = None

    def _init(self, image, box) -> bool:
        if not super()._init(image, box):
            return False
        self._change = 0.0
        b = self._last
        k = self.SIDE / np.sqrt(b[2] * b[3])
        self._size = (max(4, int(round(b[2] * k))), max(4, int(round(b[3] * k))))
        self._tmpl = self._patch(_gray(image), b)
        return True

    def _patch(self, gray, box) -> np.ndarray:
        x, y, w, h = box
        m = self.CONTEXT
        x, y, w, h = x + w / 2 - m * w / 2, y + h / 2 - m * h / 2, m * w, m * h
        tw, th = self._size
        sx, sy = tw / max(w, 1.0), th / max(h, 1.0)
        M = np.array([[sx, 0, -x * sx], [0, sy, -y * sy]], np.float32)
        return cv2.warpAffine(gray, M, (tw, th), flags=cv2.INTER_AREA if sx < 1 else cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE).astype(np.float32)

    def _box(self, image, own) -> np.ndarray:
        gray = _gray(image)
        d = float(np.log(self.SCALE_STEP))
        steps = np.asarray(self.SCALE_STEPS, float)
        c = own[:2] + own[2:] / 2
        score = []
        for k in steps:
            size = own[2:] * float(np.exp(self._change + k * d))
            p = self._patch(gray, np.r_[c - size / 2, size])
            score.append(float(cv2.matchTemplate(p, self._tmpl, cv2.TM_CCOEFF_NORMED)[0, 0]))
        score = np.array(score)
        i = int(np.argmax(score))
        step = float(steps[i])
        if 0 < i < len(score) - 1:
            den = score[i - 1] - 2 * score[i] + score[i + 1]
            if den < 0:
                step += 0.5 * (score[i - 1] - score[i + 1]) / den
        # g <= 0: the pixels only shrink CSRT's box (see the class docstring)
        self._change = min(self._change + step * d, 0.0)
        return _scaled(own, self._change)

    def learn(self, image, box) -> bool:
        if super().learn(image, box):
            return True
        r = self.cfg.template_learn_rate
        self._tmpl = (1 - r) * self._tmpl + r * self._patch(_gray(image), self._last)
        return False


class NanoTemplate(_TrackerLayer):
    """``cv2.TrackerNano`` behind the CSRT layer's interface; build it with :func:`nanotrack_factory`.

    A learned Siamese tracker places the target more precisely than the loose proposals (their
    mean IoU with the truth is ~0.67 even when the right one is picked), but its scale follows a
    fast approach or retreat only slowly (a per-frame scale penalty) and drifts on clutter.  So the
    fused box keeps the template's centre and aspect; its size is the template's times the scale of
    the agreeing proposals relative to it (geometric mean of the w and h ratios), low-passed over
    frames (``template_scale_alpha``: one proposal's size is too noisy -- per frame it costs more
    than it corrects) and weighted in log space by ``template_blend`` (0 = the template's size).
    The ratio is measured only where a chosen proposal agrees with a confident template; a
    disagreeing or missing proposal leaves the CSRT rule (the proposal alone, or the template
    carried at the corrected size).  A re-initialisation starts the ratio again."""

    learned = True

    def __init__(self, cfg, factory):
        super().__init__(cfg, factory)
        self._log_scale = None  # low-passed log(proposal size / template size); None = not measured yet

    def _init(self, image, box) -> bool:
        if not super()._init(image, box):
            return False  # not restarted: the tracker it had keeps its scale ratio too
        self._log_scale = None
        return True

    def _scaled(self, tmpl_box) -> np.ndarray:
        t = np.asarray(tmpl_box, float)
        if self._log_scale is None or self.cfg.template_blend <= 0:
            return t
        return _scaled(t, self.cfg.template_blend * self._log_scale)

    def fuse(self, chosen, tmpl_box, conf: float, tracking: bool, measured: bool = True):
        """``measured``: ``chosen`` is a proposal (its size is a measurement of the target's)."""
        cfg = self.cfg
        ok_t = tmpl_box is not None and conf >= cfg.template_min_conf
        if chosen is not None and ok_t and _iou(chosen, tmpl_box) >= cfg.template_fuse_min_iou:
            t, c = np.asarray(tmpl_box, float), np.asarray(chosen, float)
            if measured and np.all(c[2:] > 0) and np.all(t[2:] > 0):
                r = float(np.mean(np.log(c[2:] / t[2:])))
                a = cfg.template_scale_alpha
                self._log_scale = r if self._log_scale is None else a * self._log_scale + (1 - a) * r
            return self._scaled(t)
        if chosen is None and ok_t and tracking and cfg.template_carry:
            return self._scaled(tmpl_box)
        return super().fuse(chosen, tmpl_box, conf, tracking)

    def _confidence(self) -> float:
        c = float(self._t.getTrackingScore())
        return min(max(c, 0.0), 1.0) if np.isfinite(c) else 0.0


def nanotrack_factory(weights_dir: str | os.PathLike):
    """A zero-argument factory of ``cv2.TrackerNano`` on the NanoTrack V2 pair in ``weights_dir``
    (exactly one ``*backbone*.onnx`` and one ``*head*.onnx``), checked here: the folder exists, the
    pair loads and tracks one synthetic frame.  Raises :class:`TemplateError` otherwise."""
    d = Path(os.path.expanduser(str(weights_dir))).absolute()
    if not str(weights_dir).strip():
        raise TemplateError("nanotrack needs a weights folder (tracker.template_weights_dir)")
    if not d.is_dir():
        raise TemplateError(f"nanotrack weights folder {d} does not exist or is not a folder")
    bb, hd = sorted(d.glob("*backbone*.onnx")), sorted(d.glob("*head*.onnx"))
    if len(bb) != 1 or len(hd) != 1:
        raise TemplateError(f"nanotrack weights folder {d}: needs exactly one *backbone*.onnx and one *head*.onnx, "
                            f"found {[p.name for p in bb] or 'no backbone'} and {[p.name for p in hd] or 'no head'}")
    create = getattr(cv2, "TrackerNano_create", None)
    if create is None or not hasattr(cv2, "TrackerNano_Params"):
        raise TemplateError(f"this OpenCV ({cv2.__version__}) has no TrackerNano (OpenCV >= 4.7 with its dnn module)")

    def factory():
        p = cv2.TrackerNano_Params()
        p.backbone = str(bb[0])
        p.neckhead = str(hd[0])
        return create(p)

    # one synthetic frame: a corrupt file fails to load, a swapped / foreign pair fails to run
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (128, 128, 3), dtype=np.uint8)
    try:
        t = factory()
        t.init(img, (48, 48, 32, 32))
        ok, _ = t.update(img)
        score = float(t.getTrackingScore())
    except cv2.error as e:
        msg = " ".join(str(e).split())
        raise TemplateError(f"nanotrack weights {bb[0].name} + {hd[0].name} in {d} do not load / run in OpenCV "
                            f"{cv2.__version__}: {msg[:300]}") from None
    if not ok or not np.isfinite(score):
        raise TemplateError(f"nanotrack weights {bb[0].name} + {hd[0].name} in {d} load but do not track "
                            f"(a frame tracked on itself failed, score {score})")
    return factory


def csrt_factory(create, cfg):
    """A zero-argument factory of CSRT trackers (``create``: OpenCV's ``TrackerCSRT_create``) with
    the profile's ``tracker.csrt_*`` parameters (``companion.config.tracker.CSRT_PARAMS``)."""
    from companion.config.tracker import CSRT_PARAMS

    params_cls = getattr(cv2, "TrackerCSRT_Params", None) or getattr(getattr(cv2, "legacy", None), "TrackerCSRT_Params", None)
    values = {attr: getattr(cfg, key) for key, attr in CSRT_PARAMS.items() if hasattr(cfg, key)}

    def factory():
        p = params_cls()
        for attr, v in values.items():
            setattr(p, attr, v)
        return create(p)

    return factory
