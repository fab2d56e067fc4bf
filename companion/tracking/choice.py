"""The tracker's choice of this frame's box among the scored proposals (a mixin of
:class:`companion.tracking.tracker.Tracker`, called under its state lock).

* :meth:`Choice._choose` -- the paper's rule (+ the template layer): the best box scoring the
  state's threshold (``accept_score_min`` while TRACKING, ``reacquire_score_min`` else), template-led
  while the template is confident;
* :meth:`Choice._choose_learned` -- with the learned-online layer: its filter's confidence decides
  whether the target is seen at all, and where.
"""

from __future__ import annotations

import numpy as np

from companion.messages import TrackState
from companion.tracking.scoring import iou_one_to_many


class Choice:
    def _choose(self, boxes, s, terms, t, tmpl_box, tmpl_conf, use_tmpl):
        """The paper's choice (+ the template layer): the best box scoring the state's threshold."""
        cfg = self.cfg
        thr = cfg.accept_score_min if self.state == TrackState.TRACKING else cfg.reacquire_score_min
        lead = (use_tmpl and getattr(cfg, "template_lead", False) and self.state == TrackState.TRACKING
                and tmpl_box is not None and tmpl_conf >= cfg.template_min_conf)
        if lead and len(boxes):
            # Template-led: a proposal that disagrees with a confident template is a distractor until
            # the template has found no support for the patience time; then it must re-acquire.
            agree = iou_one_to_many(tmpl_box, boxes) >= cfg.template_fuse_min_iou
            ds = self._disagree_since
            if ds is None or t - ds <= cfg.template_lead_patience_s:
                s = np.where(agree, s, -np.inf)
            else:
                s = np.where(agree | (s >= cfg.reacquire_score_min), s, -np.inf)
        best = int(np.argmax(s)) if len(s) else -1
        chosen = None
        if best >= 0 and np.isfinite(s[best]) and s[best] >= thr:
            chosen = boxes[best].copy()
            self._score = float(s[best])
        self.last_terms = {k: (v[best] if best >= 0 and len(v) else 0.0) for k, v in terms.items()}
        from_proposal = chosen is not None
        if not lead or from_proposal:  # a chosen proposal (agreeing, or a re-acquisition) ends the wait
            self._disagree_since = None
        elif self._disagree_since is None:
            self._disagree_since = t
        if use_tmpl:
            chosen = self.refiner.fuse(chosen, tmpl_box, tmpl_conf, self.state == TrackState.TRACKING)
            if chosen is not None and not from_proposal:
                self._score = float(tmpl_conf)
        return chosen, best, from_proposal

    def _choose_learned(self, boxes, s, terms, res, tmpl_box, tmpl_conf, use_tmpl):
        """The learned layer decides: while its filter is confident (peak >= dcf_confidence_min of
        its running mean on the target) the target
        is where it peaks -- the best proposal agreeing with it gives the size, the template layer
        refines, the box is centred between them and the peak; else no box (COASTING), and the best
        box scoring ``reacquire_score_min`` becomes where the filter looks next frame."""
        cfg = self.cfg
        self._candidate = None
        if res.confidence < cfg.dcf_confidence_min:
            best = int(np.argmax(s)) if len(s) else -1
            if self.state != TrackState.TRACKING and best >= 0 and np.isfinite(s[best]) and s[best] >= cfg.reacquire_score_min:
                self._candidate = boxes[best].copy()
            self.last_terms = {k: (v[best] if best >= 0 and len(v) else 0.0) for k, v in terms.items()}
            return None, best, False
        iou_d = iou_one_to_many(res.box, boxes)
        if len(boxes):
            terms["dcf"] = cfg.lambda_dcf * iou_d
            s = s + terms["dcf"]
        s = np.where(iou_d >= cfg.template_fuse_min_iou, s, -np.inf)  # only boxes where the filter sees the target
        best = int(np.argmax(s)) if len(s) else -1
        from_proposal = best >= 0 and bool(np.isfinite(s[best]))
        base = boxes[best].copy() if from_proposal else np.asarray(res.box, float)
        self._score = float(s[best]) if from_proposal else float(res.confidence)
        self.last_terms = {k: (v[best] if from_proposal else 0.0) for k, v in terms.items()}
        if use_tmpl:
            base = self.refiner.fuse(base, tmpl_box, tmpl_conf, True)
        c = 0.5 * (base[:2] + base[2:] / 2 + res.box[:2] + res.box[2:] / 2)
        return np.array([c[0] - base[2] / 2, c[1] - base[3] / 2, base[2], base[3]]), best, from_proposal
