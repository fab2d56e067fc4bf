"""Phase 2 of :meth:`companion.tracking.tracker.Tracker.update` -- the pixel layers' work -- and
:meth:`PixelPhase.prepare`, which starts it early (a mixin of ``Tracker``).

The pixel work of a frame (the template layer's and the learned layer's deferred learn of the
previous frame's box, then their locate in this frame) does not need this frame's detections, so
the app runs ``prepare(image, t_s)`` in a helper thread WHILE the detector runs on the frame, and
``update(detections, image)`` with the same image object takes the result: on two cores the frame
then costs about max(detector, pixel layers) instead of their sum.

``update`` returns exactly what it returns without ``prepare``: the layers' flags are the ones taken
before their learn (as a plain update takes them), the priors are re-read at ``update`` (predicts
run meanwhile), and a layer that reads its prior locates again when that prior moved (its locate is
pure then); a layer whose locate ignores the prior (``prior_free``: CSRT, NanoTrack, whose update
changes their own state) is never located twice.  A prepared frame whose update never comes (a
failed detection) only means those layers have seen one frame more.
"""

from __future__ import annotations

from collections import namedtuple

import numpy as np

from companion.messages import TrackState

# phase 1's snapshot: the reset generation, which layers run, their priors (frame time)
PixelSnapshot = namedtuple("PixelSnapshot", "gen use_tmpl use_dcf prior dcf_prior")


def _same(a, b) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


class PixelPhase:
    _prepared = None  # (image, snapshot, results) of prepare(), for update() on that image

    def _pixels(self, image_bgr, snap: PixelSnapshot):
        """Learn the previous frame's fused box (deferred to here so that nothing runs after the
        commit: a recording's call order stays the order in which the state changed), then the
        layers' own estimates in this frame.  -> (image kept for the next learn, template box,
        template confidence, learned layer's result)."""
        pending, self._pending_learn = self._pending_learn, None
        if pending is not None and pending[0] == snap.gen:
            if self.refiner is not None and pending[1] is not None:
                self.refiner.learn(pending[1], pending[2])
            if self.learned is not None and pending[3]:  # confirmed frames only: the filter stays a witness
                self.learned.learn(pending[2])  # on the features it kept from that frame's window
        tmpl_box, tmpl_conf = (None, 0.0)
        if snap.use_tmpl:
            image_bgr = np.array(image_bgr, copy=True)  # kept for the deferred learn: the camera may reuse its buffer
            tmpl_box, tmpl_conf = self.refiner.locate(image_bgr, snap.prior)
        dcf_res = self.learned.locate(image_bgr, snap.dcf_prior) if snap.use_dcf else None
        return image_bgr, tmpl_box, tmpl_conf, dcf_res

    def prepare(self, image_bgr, t_s: float) -> None:
        """Optional, before ``update(detections, image_bgr)`` with the SAME image object (frame time
        ``t_s``), from another thread while the detector runs: this frame's pixel work, now.
        A no-op when idle or without pixel layers."""
        if image_bgr is None or (self.refiner is None and self.learned is None):
            return
        with self._pix_lock:
            with self._lock:
                if self.state == TrackState.IDLE:
                    return
                snap = self._snapshot(float(t_s), image_bgr)
            if snap.use_tmpl or snap.use_dcf or self._pending_learn is not None:
                self._prepared = (image_bgr, snap, self._pixels(image_bgr, snap))

    def _pixel_phase(self, image_bgr, snap: PixelSnapshot):
        """Phase 2 for ``update``: prepare()'s results when it ran on this image, else the work now.
        -> (kept image, template box, confidence, learned result, the snapshot in force)."""
        prep, self._prepared = self._prepared, None
        if prep is None or prep[0] is not image_bgr or prep[1].gen != snap.gen:
            return (*self._pixels(image_bgr, snap), snap)
        early, (kept, tmpl_box, tmpl_conf, dcf_res) = prep[1], prep[2]
        if early.use_tmpl and not getattr(self.refiner, "prior_free", False) and not _same(early.prior, snap.prior):
            tmpl_box, tmpl_conf = self.refiner.locate(kept, snap.prior)
        if early.use_dcf and not _same(early.dcf_prior, snap.dcf_prior):
            dcf_res = self.learned.locate(kept, snap.dcf_prior)
        return kept, tmpl_box, tmpl_conf, dcf_res, early._replace(prior=snap.prior, dcf_prior=snap.dcf_prior)
