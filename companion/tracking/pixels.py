"""Phase 2 of :meth:`companion.tracking.tracker.Tracker.update` -- the pixel layers' work -- and
:meth:`PixelPhase.prepare`, which starts it early (a mixin of ``Tracker``).

The pixel layers' work on a frame (their deferred learn of the previous frame's box, then the
template layer's locate and the learned layer's look at its window) does not need this frame's
detections, so the app runs ``prepare(image, t_s)`` in a helper thread WHILE the detector runs on
the frame, and ``update(detections, image)`` with the same image object takes the result: the
detector's backbone passes and proposals, the template layer (CSRT) and -- in a thread of its own
-- the learned layer's backbone pass then share the two cores instead of the learned layer running
after the detector.

``update`` returns exactly what it returns without ``prepare``: the template's flag is the one
taken before its learn (as a plain update takes it), the priors are re-read at ``update`` (predicts
run meanwhile); a layer that reads its prior (NCC, whose locate is pure) locates again when that
prior moved; a layer whose locate ignores the prior (``prior_free``: CSRT, NanoTrack, whose update
moves their own state) never locates twice; the learned layer's look is used only when update's
prior gives the very same window (:meth:`DeepDcf.place`), else it looks again.  Predicts that have
not yet reached the frame's time when ``prepare`` runs will move the learned layer's prior (the
velocity extrapolation becomes the integrated gyro motion), so ``prepare`` leaves the look to
``update`` then.  A prepared frame whose update never comes (a failed detection) only means the
template layer has seen one frame more.
"""

from __future__ import annotations

from collections import namedtuple
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from companion.messages import TrackState

# phase 1's snapshot: the reset generation, which layers run, their priors (frame time)
PixelSnapshot = namedtuple("PixelSnapshot", "gen use_tmpl use_dcf prior dcf_prior")


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


class PixelPhase:
    _prepared = None  # (image, snapshot, template results, learned look) of prepare(), for update() on that image
    _learned_pool = None  # prepare()'s thread for the learned layer (created on first use)

    def _take_pending(self, gen: int):
        """The previous frame's box for the layers to learn (None if none / another target)."""
        pending, self._pending_learn = self._pending_learn, None
        return pending if pending is not None and pending[0] == gen else None

    def _template_pixels(self, image_bgr, snap: PixelSnapshot, pending):
        """The template layer learns the previous frame's fused box (deferred to here so that
        nothing runs after the commit: a recording's call order stays the order in which the state
        changed), then locates.  -> (image kept for its next learn, box, confidence)."""
        if pending is not None and self.refiner is not None and pending[1] is not None:
            self.refiner.learn(pending[1], pending[2])
        if not snap.use_tmpl:
            return image_bgr, None, 0.0
        kept = np.array(image_bgr, copy=True)  # kept for the deferred learn: the camera may reuse its buffer
        return (kept, *self.refiner.locate(kept, snap.prior))

    def _learned_pixels(self, image_bgr, snap: PixelSnapshot, pending, look=None):
        """The learned layer learns the previous frame's box (on the features it kept from that
        frame's window), then locates (from prepare()'s ``look`` when it saw the same window).
        -> its result or None."""
        if pending is not None and self.learned is not None:
            self.learned.learn(pending[2])
        if not snap.use_dcf:
            return None
        res = self.learned.place(look, snap.dcf_prior) if look is not None else None
        return res if res is not None else self.learned.locate(image_bgr, snap.dcf_prior)

    def _look_early(self, t_s: float) -> bool:
        """Under the state lock: whether update's learned-layer prior will be prepare's.  Not when
        predicts with rates are still to reach the frame's time (they replace the velocity
        extrapolation by the gyro-driven motion): a look now would be done twice."""
        return not (self._gyro_seen and self._t is not None and self._t < t_s)

    def prepare(self, image_bgr, t_s: float) -> None:
        """Optional, before ``update(image_bgr, detections)`` with the SAME image object (frame time
        ``t_s``), from another thread while the detector runs: the pixel layers' work, now.
        A no-op when idle or without pixel layers."""
        if image_bgr is None or (self.refiner is None and self.learned is None):
            return
        with self._pix_lock:
            with self._lock:
                if self.state == TrackState.IDLE:
                    return
                snap = self._snapshot(float(t_s), image_bgr)
                early = self._look_early(float(t_s))
            pending = self._take_pending(snap.gen)
            # the learned layer in a thread of its own beside the template layer (CSRT): on two cores
            # the two would otherwise be one serial chain longer than the detector beside them
            learned = None
            if self.learned is not None and (pending is not None or (snap.use_dcf and early)):
                if self._learned_pool is None:
                    self._learned_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tracker-learned")
                learned = self._learned_pool.submit(self._learned_early, image_bgr, snap, pending, early)
            try:
                tmpl = self._template_pixels(image_bgr, snap, pending)
            finally:
                look = learned.result() if learned is not None else None
            self._prepared = (image_bgr, snap, tmpl, look)

    def close(self) -> None:
        """Join prepare()'s learned-layer thread (a later prepare() starts a new one)."""
        pool, self._learned_pool = self._learned_pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def _learned_early(self, image_bgr, snap: PixelSnapshot, pending, early: bool):
        """prepare()'s learned-layer part: learn the pending box (both layers learn it here: nothing
        is left pending), then look at this frame's window.  -> the look or None."""
        if pending is not None:
            self.learned.learn(pending[2])
        return self.learned.look(image_bgr, snap.dcf_prior) if snap.use_dcf and early else None

    def _pixel_phase(self, image_bgr, snap: PixelSnapshot):
        """Phase 2 for ``update``: the pixel layers' part from prepare() when it ran on this image,
        else now.  -> (kept image, template box, confidence, learned result, the snapshot in force)."""
        prep, self._prepared = self._prepared, None
        pending = self._take_pending(snap.gen)
        look = None
        if prep is None or prep[0] is not image_bgr or prep[1].gen != snap.gen:
            kept, tmpl_box, tmpl_conf = self._template_pixels(image_bgr, snap, pending)
        else:
            early, (kept, tmpl_box, tmpl_conf), look = prep[1], prep[2], prep[3]
            if early.use_tmpl and not getattr(self.refiner, "prior_free", False) and not _same(early.prior, snap.prior):
                tmpl_box, tmpl_conf = self.refiner.locate(kept, snap.prior)
            snap = snap._replace(use_tmpl=early.use_tmpl)
        return kept, tmpl_box, tmpl_conf, self._learned_pixels(kept, snap, pending, look), snap
