"""The multi-layered single-target tracker, implementing :class:`companion.protocols.TargetTracker`:
the one wrapper that owns the threading around the tracker's decisions
(:class:`companion.tracking.core.TrackerCore`, plain synchronous code: layers, states, latency
are described there).  The wrapper extends the core rather than holding one, so the state that
tools and tests read (``ekf``, ``state``, ``refiner``...) and a subclass's override of a phase
(tools/honest_diag.py's ``_commit``) stay where they were.

Threading: ``predict`` runs at IMU rate on the app's loop thread, ``update`` on the perception
worker, ``prepare`` in a helper thread of the perception stage while the detector runs, ``start`` /
``release`` from the operator.  Two locks: the state lock ``_lock`` (the filter state, held for
sub-millisecond sections only) and the pixel lock ``_pix_lock`` (the pixel layers' work, which
``predict`` never takes); order ``_pix_lock`` -> ``_lock``.

Promises
--------
* ``predict`` never waits for pixel work: it takes only the state lock, which no phase holds
  during a locate, learn, layer start or click search.  ``concurrent_predict = True`` tells the
  app it need not hold its own lock around ``update`` (it would stall the IMU-rate ``predict``).
* ``update`` is three-phase: a locked snapshot (which layers run, their priors at the frame's
  time), the pixel work unlocked (under ``_pix_lock``), then a locked commit (association + EKF
  update, recomputed from the state as it is then: predicts that ran meanwhile are accounted for
  by the latency lag).  Updates, starts and prepares are serialised by ``_pix_lock``: the pixel
  layers see one call at a time, in order.
* Dropped commits: ``start`` and ``release`` each bump a generation.  ``start`` takes the pixel
  lock (it waits for an update or prepare in flight, and its click search and layer start are
  pixel work); ``release`` takes only the state lock, so it can come during an update's pixel
  work: that update's commit is dropped (it returns the estimate of the state as it is then and
  changes nothing).  A learn deferred, or a ``prepare`` made, for an older generation is never
  used; a ``start`` released during its layer start leaves the layers reset, not started.
* ``prepare(image, t_s)`` runs the pixel work early (the learned layer in a thread of its own,
  joined by ``close``); the next ``update`` whose image IS that object (identity, not equality)
  and whose target is the same takes it, and returns exactly what it returns without ``prepare``
  (see ``companion.tracking.pixels``).  Any other update does the pixel work itself.
* Call order: every ``start`` / ``predict`` / ``update`` / ``release`` returns its estimate stamped
  (``TargetEstimate.call_seq``, counted under the state lock in the section where the call takes
  effect: a start's selection, a predict, an update's commit or dropped commit, a release).
  Nothing changes the filter state outside a stamped section, so the calls re-issued in
  ``call_seq`` order integrate the filter over the same steps -- the order a recording of the calls
  (operator/tap.py, which records each as it returns: at a fine thread switch interval a few in
  10^4 return out of that order) is replayed in.
"""

from __future__ import annotations

import dataclasses
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from companion.frames import PinholeCamera
from companion.messages import BoxPrompt, Detections, PointPrompt, TargetEstimate, TrackerPrompt, TrackState
from companion.tracking.click import click_start
from companion.tracking.core import TrackerCore


class Tracker(TrackerCore):
    """``Tracker(cfg: TrackerConfig, camera: PinholeCamera | None, refiner="auto", learned="auto")``.

    ``refiner="auto"`` builds the profile's template layer (None when it is off), ``learned="auto"``
    its learned-online layer (``lambda_dcf > 0``).  Both only act on frames whose image the caller
    passes (``start(image_bgr, detections, prompt)`` / ``update(image_bgr, detections)``, not None).
    """

    concurrent_predict = True  # predict() never waits for the pixel work of update()/start()

    def __init__(self, cfg, camera: PinholeCamera | None = None, refiner="auto", learned="auto"):
        if isinstance(refiner, str) and refiner == "auto":
            from companion.tracking.template import build_template_layer

            refiner = build_template_layer(cfg)
        if isinstance(learned, str) and learned == "auto":
            learned = None
            if getattr(cfg, "lambda_dcf", 0.0) > 0:
                from companion.tracking.learned import DeepDcf

                learned = DeepDcf()
        self._lock = threading.Lock()  # the filter state: held for sub-ms sections only
        self._pix_lock = threading.Lock()  # the pixel layers' work; order: _pix_lock -> _lock
        self._gen = 0  # bumped by every start / release: an update that straddles one is dropped
        self._calls = 0  # calls that took effect so far: each result's call_seq (see Promises)
        self._pending_learn = None  # (gen, image, box, confirmed) the layers learn before the next locate
        self._prepared = None  # (image, gen, snapshot, template result, learned look) of prepare()
        self._learned_pool = None  # prepare()'s thread for the learned layer (created on first use)
        super().__init__(cfg, camera, refiner, learned)

    def _stamped(self, est: TargetEstimate) -> TargetEstimate:
        """``est`` with the next call_seq.  Under the state lock, where the call takes effect."""
        self._calls += 1
        return dataclasses.replace(est, call_seq=self._calls)

    def _take_pending(self, gen: int):
        """The previous frame's learn for the pixel work: (image, box, confirmed), None if none or
        of another target."""
        pending, self._pending_learn = self._pending_learn, None
        return pending[1:] if pending is not None and pending[0] == gen else None

    # ------------------------------------------------------------------ protocol
    def start(self, image_bgr, detections: Detections | None, prompt: TrackerPrompt) -> TargetEstimate:
        """Start on a new target (``TargetTracker.start``).  ``PointPrompt``: the object under the
        point (:func:`companion.tracking.click.click_start`: a proposal that contains it at a
        plausible scale, else a native-resolution local search of ``image_bgr``; the box contains
        the click), IDLE if the point is outside / nothing found.  ``BoxPrompt``: the given box; its
        appearance is the best-overlapping detection's feature.  The pixel layers start on
        ``image_bgr`` (none when it is None)."""
        point = isinstance(prompt, PointPrompt)
        if not point and not isinstance(prompt, BoxPrompt):
            raise TypeError(f"not a tracker prompt: {prompt!r} (expected PointPrompt or BoxPrompt)")
        with self._pix_lock:
            # the click search is pixel work (local proposals at native resolution): state lock free
            found = click_start(image_bgr, detections, prompt.x_px, prompt.y_px) if point else None
            with self._lock:
                self._gen += 1
                gen = self._gen
                if point:
                    est, box = self._select_point(detections, found)
                else:
                    est, box = self._select_box(prompt.box_xywh_px, detections)
                est = self._stamped(est)
            self._pending_learn = None
            self._start_layers(image_bgr, box if gen == self._gen else None)
            return est

    def predict(self, t_s: float, gyro_frd_radps: np.ndarray | None) -> TargetEstimate:
        with self._lock:
            return self._stamped(self._predict(t_s, gyro_frd_radps))

    def mask_box(self) -> np.ndarray | None:
        """The mask box of the estimate the state gives now (tools; the app reads the estimate's)."""
        with self._lock:
            return self._mask()

    def release(self) -> TargetEstimate:
        with self._lock:
            self._gen += 1
            self._reset()
            return self._stamped(self._estimate())

    def update(self, image_bgr, detections: Detections) -> TargetEstimate:
        """Associate one frame's detections; ``image_bgr`` (the same frame's, or None) feeds the
        pixel layers (template, learned, colour).  Three-phase (see Promises)."""
        with self._pix_lock:
            t = float(detections.t_s)
            with self._lock:  # phase 1: snapshot
                if self.state == TrackState.IDLE:
                    return self._stamped(self._estimate(t))
                gen, snap = self._gen, self._snapshot(t, image_bgr)
            # phase 2, unlocked: the pixel layers (done already when prepare() ran on this image)
            prep, self._prepared = self._prepared, None
            pending = self._take_pending(gen)
            if prep is not None and prep[0] is image_bgr and prep[1] == gen:
                work = self._pixel_work_prepared(snap, *prep[2:], pending)
            else:
                work = self._pixel_work(image_bgr, snap, pending)
            kept, tmpl_box, tmpl_conf, dcf_res, use_tmpl = work
            with self._lock:  # phase 3: association + EKF update, atomic
                if gen != self._gen or self.state == TrackState.IDLE:
                    est = self._estimate(t)  # released / re-selected meanwhile: drop this frame
                else:
                    est, learn_box = self._commit(detections, t, tmpl_box, tmpl_conf, use_tmpl, dcf_res, kept)
                    if learn_box is not None:  # learnt at the start of the next update (or never, on a reset)
                        self._pending_learn = (gen, kept if use_tmpl else None, learn_box,
                                               est.state == TrackState.TRACKING)
                return self._stamped(est)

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
                gen, snap = self._gen, self._snapshot(float(t_s), image_bgr)
                early = self._look_early(float(t_s))
            pending = self._take_pending(gen)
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
            self._prepared = (image_bgr, gen, snap, tmpl, look)

    def close(self) -> None:
        """Join prepare()'s learned-layer thread (a later prepare() starts a new one)."""
        pool, self._learned_pool = self._learned_pool, None
        if pool is not None:
            pool.shutdown(wait=True)
