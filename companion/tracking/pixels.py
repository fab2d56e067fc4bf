"""Phase 2 of an update -- the pixel layers' work -- as plain synchronous steps (a mixin of
:class:`companion.tracking.core.TrackerCore`); when it runs, and prepare()'s early start of it
in a helper thread, are :class:`companion.tracking.tracker.Tracker`'s.

The pixel layers' work on a frame (their deferred learn of the previous frame's box, then the
template layer's locate and the learned layer's look at its window) does not need this frame's
detections, so the app runs ``prepare(image, t_s)`` in a helper thread WHILE the detector runs on
the frame, and ``update(image, detections)`` with the same image object takes the result: the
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

``pending`` below is the previous frame's learn, ``(image kept for the template, box, confirmed)``
or None.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np

# phase 1's snapshot: which layers run, their priors (frame time)
PixelSnapshot = namedtuple("PixelSnapshot", "use_tmpl use_dcf prior dcf_prior")


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


class PixelWork:
    def _template_pixels(self, image_bgr, snap: PixelSnapshot, pending):
        """The template layer learns the previous frame's fused box (deferred to here so that
        nothing runs after the commit: a recording's call order stays the order in which the state
        changed), then locates.  -> (image kept for its next learn, box, confidence)."""
        if pending is not None and self.refiner is not None and pending[0] is not None:
            self.refiner.learn(pending[0], pending[1])
        if not snap.use_tmpl:
            return image_bgr, None, 0.0
        kept = np.array(image_bgr, copy=True)  # kept for the deferred learn: the camera may reuse its buffer
        return (kept, *self.refiner.locate(kept, snap.prior))

    def _learned_pixels(self, image_bgr, snap: PixelSnapshot, pending, look=None):
        """The learned layer learns the previous frame's box (on the features it kept from that
        frame's window), then locates (from prepare()'s ``look`` when it saw the same window).
        -> its result or None."""
        if pending is not None and self.learned is not None:
            self.learned.learn(pending[1])
        if not snap.use_dcf:
            return None
        res = self.learned.place(look, snap.dcf_prior) if look is not None else None
        return res if res is not None else self.learned.locate(image_bgr, snap.dcf_prior)

    def _look_early(self, t_s: float) -> bool:
        """Whether update's learned-layer prior will be prepare's (read with the snapshot).  Not
        when predicts with rates are still to reach the frame's time (they replace the velocity
        extrapolation by the gyro-driven motion): a look now would be done twice."""
        return not (self._gyro_seen and self._t is not None and self._t < t_s)

    def _learned_early(self, image_bgr, snap: PixelSnapshot, pending, early: bool):
        """prepare()'s learned-layer part: learn the pending box (both layers learn it here: nothing
        is left pending), then look at this frame's window.  -> the look or None."""
        if pending is not None:
            self.learned.learn(pending[1])
        return self.learned.look(image_bgr, snap.dcf_prior) if snap.use_dcf and early else None

    def _pixel_work(self, image_bgr, snap: PixelSnapshot, pending):
        """Phase 2, all of it now.  -> (kept image, template box, confidence, learned result,
        whether the template layer ran)."""
        kept, tmpl_box, tmpl_conf = self._template_pixels(image_bgr, snap, pending)
        return kept, tmpl_box, tmpl_conf, self._learned_pixels(kept, snap, pending), snap.use_tmpl

    def _pixel_work_prepared(self, snap: PixelSnapshot, early: PixelSnapshot, tmpl, look, pending):
        """Phase 2 finished from prepare()'s part on this image (its snapshot ``early``, template
        result ``tmpl`` and learned ``look``) with update's snapshot ``snap``.  -> as _pixel_work."""
        kept, tmpl_box, tmpl_conf = tmpl
        if early.use_tmpl and not getattr(self.refiner, "prior_free", False) and not _same(early.prior, snap.prior):
            tmpl_box, tmpl_conf = self.refiner.locate(kept, snap.prior)
        snap = snap._replace(use_tmpl=early.use_tmpl)
        return kept, tmpl_box, tmpl_conf, self._learned_pixels(kept, snap, pending, look), snap.use_tmpl
