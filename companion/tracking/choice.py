"""The tracker's choice of this frame's box among the scored proposals (a mixin of
:class:`companion.tracking.core.TrackerCore`).

* :meth:`Choice._choose` -- the paper's rule (+ the template layer): the best box scoring the
  state's threshold (``accept_score_min`` while TRACKING, ``reacquire_score_min`` else), template-led
  while the template is confident;
* :meth:`Choice._choose_learned` -- with the learned-online layer: its filter's confidence decides
  whether the target is seen at all, and where.
"""

from __future__ import annotations

import numpy as np

from companion.messages import TrackState
from companion.tracking.scoring import gather_parts, iou_one_to_many


def dcf_confidence(psr: float, psr_min: float) -> float:
    """The learned layer's weight in [0, 1) from its peak-to-sidelobe ratio: ``1 - psr_min / psr``,
    0 where the filter is blind (``psr <= psr_min``) and 1 for a sharp peak (``psr_min = 0``: 1)."""
    if not psr_min > 0:
        return 1.0
    if not (np.isfinite(psr) and psr > psr_min):
        return 0.0
    return float(1.0 - psr_min / psr)


class Choice:
    def _choose(self, boxes, s, terms, tmpl_box, tmpl_conf, use_tmpl):
        """The paper's choice (+ the template layer): the best box scoring the state's threshold."""
        cfg = self.cfg
        # a confident learned template (NanoTrack) still follows the target while the state is
        # COASTING (the layers disagree): its own score, not the state, says whether it has lost it
        following = self.state == TrackState.TRACKING or (
            self.state == TrackState.COASTING and self._learned_template_leads(use_tmpl, tmpl_box, tmpl_conf))
        thr = cfg.accept_score_min if following else cfg.reacquire_score_min
        lead = (use_tmpl and getattr(cfg, "template_lead", False) and following
                and tmpl_box is not None and tmpl_conf >= cfg.template_min_conf)
        if lead and len(boxes):
            # Template-led: a proposal that disagrees with a confident template is a distractor on
            # the first frame without an agreeing one (the template carries it); from the next such
            # frame on it is a re-acquisition (it must score reacquire_score_min).
            agree = iou_one_to_many(tmpl_box, boxes) >= cfg.template_fuse_min_iou
            s = np.where(agree | (self._unsupported & (s >= cfg.reacquire_score_min)), s, -np.inf)
        best = int(np.argmax(s)) if len(s) else -1
        chosen = None
        if best >= 0 and np.isfinite(s[best]) and s[best] >= thr:
            chosen = boxes[best].copy()
            self._score = float(s[best])
        self.last_terms = {k: (v[best] if best >= 0 and len(v) else 0.0) for k, v in terms.items()}
        from_proposal = chosen is not None
        # a chosen proposal (agreeing, or a re-acquisition) ends the template's unsupported run
        self._unsupported = bool(lead and not from_proposal)
        if use_tmpl:
            if (from_proposal and not self.refiner.learned and tmpl_box is not None
                    and tmpl_conf >= cfg.template_min_conf
                    and iou_one_to_many(tmpl_box, chosen[None])[0] >= cfg.template_fuse_min_iou):
                # a proposal that agrees with the template: with the proposals that complete it
                # as a part of the template's box (the generator finds parts; scoring.gather_parts).
                # Not for a learned template: there the proposal measures the template's scale
                # (NanoTemplate.fuse), and grown towards its box it would only measure the box itself
                chosen = gather_parts(chosen, boxes, tmpl_box)
            chosen = self.refiner.fuse(chosen, tmpl_box, tmpl_conf, following)
            if chosen is not None and not from_proposal:
                self._score = float(tmpl_conf)
        return chosen, best, from_proposal

    def _learned_template_leads(self, use_tmpl, tmpl_box, tmpl_conf) -> bool:
        """A learned template layer (``refiner.learned``: NanoTrack) that is confident leads the
        other layers: it places the target better than they do and knows when it has lost it."""
        return (use_tmpl and self.refiner.learned and tmpl_box is not None
                and tmpl_conf >= self.cfg.template_min_conf)

    def _choose_learned(self, boxes, s, terms, res, tmpl_box, tmpl_conf, use_tmpl):
        """With the learned layer: its filter *sees* the target when its peak-to-sidelobe ratio is
        at least ``dcf_psr_min``; then it scores the boxes (``lambda_dcf * IOU(b_dcf, b)``) and the
        paper's choice runs on those scores.  The frame is *confirmed* (TRACKING) only when the filter
        sees the target and the chosen box agrees with its peak (IOU >= ``template_fuse_min_iou``),
        or when the filter sees it and no box was chosen (the filter carries it).  An agreeing box
        is moved towards the peak by the filter's confidence ``w = 1 - dcf_psr_min / psr``
        (:func:`dcf_confidence`: 0 where it goes blind, ~1 for a sharp peak): its centre becomes
        ``(c_box + w c_dcf) / (1 + w)``, halfway for a sharp peak, barely moved by a weak one.  A
        chosen box the filter does not confirm still moves the estimate but is reported as
        COASTING; a confident filter that disagrees with the chosen box leads.

        Why the weight: the filter learns from the box it placed, so a peak just above
        ``dcf_psr_min`` that pulls the box halfway, as a sharp one does, drifts with its own pull
        (person9@147: PSR 11-13, the box slid 20 px a frame down off the walker and the template
        layer, restarted on the fused box, followed it; the tracker 0.07, learned layer off 0.76).
        The vote keeps its full weight: weighting it too (tried) lost the box start's P@20 and
        the click start's AUC.
        Returns (box, best, from_proposal, confirmed)."""
        cfg = self.cfg
        seen = res.psr >= cfg.dcf_psr_min
        w = dcf_confidence(res.psr, cfg.dcf_psr_min)
        iou_d = iou_one_to_many(res.box, boxes)
        if seen and len(boxes):
            terms["dcf"] = cfg.lambda_dcf * iou_d
            s = s + terms["dcf"]
        chosen, best, from_proposal = self._choose(boxes, s, terms, tmpl_box, tmpl_conf, use_tmpl)
        if not seen:  # a blind filter does not contradict a confident learned template
            return chosen, best, from_proposal, chosen is not None and self._learned_template_leads(use_tmpl, tmpl_box, tmpl_conf)
        if chosen is not None and iou_one_to_many(res.box, np.asarray(chosen, float)[None])[0] >= cfg.template_fuse_min_iou:
            c = (chosen[:2] + chosen[2:] / 2 + w * (res.box[:2] + res.box[2:] / 2)) / (1.0 + w)
            return np.array([c[0] - chosen[2] / 2, c[1] - chosen[3] / 2, chosen[2], chosen[3]]), best, from_proposal, True
        if chosen is not None and self._learned_template_leads(use_tmpl, tmpl_box, tmpl_conf):
            # the filter sees the target elsewhere than a confident learned template: the template
            # keeps the box (it re-detects better than the filter), the state says COASTING
            return chosen, best, from_proposal, False
        box = np.asarray(res.box, float)  # the filter leads: its peak, the prior's size (the template refines)
        if use_tmpl:
            box = self.refiner.fuse(box, tmpl_box, tmpl_conf, True, measured=False)  # the filter's size is the prior's
        self._score = float(res.psr)
        return box, -1, False, True
