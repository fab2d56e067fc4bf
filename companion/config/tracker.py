"""The multi-layered tracker's section (method.md section 2, and the layers beyond the paper)."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from companion.config._base import NonNeg, Pos, Unit, _Section

# --------------------------------------------------------------------------- tracker
# the tracker.csrt_* fields -> the cv2.TrackerCSRT_Params attribute each sets (tracking/cv_trackers.py, csrt_factory)
CSRT_PARAMS = {"csrt_admm_iterations": "admm_iterations", "csrt_use_segmentation": "use_segmentation"}


class EkfConfig(_Section):
    """Constant-velocity box EKF with gyro compensation (method.md section 2)."""

    q_diag: Annotated[list[NonNeg], Field(min_length=6, max_length=6)] = [0.01, 0.01, 0.01, 0.01, 0.1, 0.1]
    r_diag: Annotated[list[Pos], Field(min_length=4, max_length=4)] = [0.5, 0.5, 0.5, 0.5]
    initial_velocity_var_px2ps2: Pos = 100.0
    use_gyro: bool = True
    q_reference_dt_s: Pos = 0.01  # Q is given per step of this length (the paper's 100 Hz IMU rate)
    max_step_s: Pos = 0.02  # longer predictions are split into sub-steps (flow integration)


class TrackerConfig(_Section):
    """The multi-layered tracker (method.md section 2)."""

    lambda_iou: NonNeg = 3.0
    lambda_ekf: NonNeg = 3.0
    lambda_map: NonNeg = 4.0
    memory_alpha: Unit = 0.9  # F_mem <- alpha F_mem + (1 - alpha) F_target
    accept_score_min: NonNeg = 1.0  # best combined score below this: no association this frame
    reacquire_score_min: NonNeg = 2.4  # while coasting, a box must score this much to re-acquire
    coast_timeout_s: Pos = 2.0  # coasting longer than this = lost
    # Beyond the paper: the pixel template layer (companion/tracking/template.py) that refines the
    # loose proposals.  lambda_template = 0 and template_carry = false switch it off.
    lambda_template: NonNeg = 0.0  # weight of IOU(template box, b) in the combined score
    template_backend: Literal["ncc", "csrt", "nanotrack", "off"] = "ncc"  # csrt needs opencv-contrib (else ncc)
    # nanotrack: OpenCV's TrackerNano with the user's NanoTrack V2 ONNX files (*backbone*.onnx and
    # *head*.onnx) in this folder (~ expanded; a relative path is taken from the working directory)
    template_weights_dir: str = ""
    template_blend: Unit = 0.5  # weight of the chosen proposal in the fused box (1 = proposal only;
    # nanotrack: the weight of the proposals' low-passed scale in the box's size, in log space)
    template_scale_alpha: Unit = 0.8  # nanotrack: per-frame memory of that scale (ratio <- a ratio + (1 - a) new)
    # blend only when the proposal and the template agree this much; csrt / nanotrack: below it
    # with their own box, the template is re-initialised on the fused box (it lost the target)
    template_fuse_min_iou: Unit = 0.3
    # ncc / nanotrack: template estimates below this confidence are ignored (csrt reports success or
    # failure only: it reads no confidence)
    template_min_conf: Unit = 0.5
    template_carry: bool = False  # while TRACKING, the template's box stands in for a missing proposal
    template_learn_rate: Unit = 0.1  # ncc, csrt (its scale template): template <- (1 - r) template + r patch
    template_search_factor: Pos = 3.0  # ncc: search window side, in box sizes
    # csrt: the iterations of its filter solver (ADMM) per frame (OpenCV's
    # TrackerCSRT_Params.admm_iterations; OpenCV's default 4).  CSRT's update is the largest single
    # part of the tracking path's CPU per frame (README "Speed of the tracking path").
    csrt_admm_iterations: Annotated[int, Field(ge=1)] = 4
    # csrt: its colour segmentation of the target (a foreground / background hue histogram mask on
    # the filter; OpenCV's TrackerCSRT_Params.use_segmentation, default true).  It converts the
    # whole frame to HSV and segments the window on every frame.
    csrt_use_segmentation: bool = True
    # Template-led association: while TRACKING with a confident template, a proposal that agrees
    # with it (IOU >= template_fuse_min_iou) is chosen at accept_score_min; one that disagrees is
    # refused on the first frame without an agreeing proposal (the template carries it), and from
    # the next such frame on it is a re-acquisition (reacquire_score_min: appearance-gated).
    template_lead: bool = False
    # Beyond the paper: the learned-online layer (companion/tracking/learned.py), a correlation filter
    # on the backbone's features of a search window.  While it sees the target (peak-to-sidelobe
    # ratio >= dcf_psr_min) it scores boxes (lambda_dcf * IOU(b_dcf, b)) and places the box; the state
    # is TRACKING only when it sees the target where the box is (else COASTING).  lambda_dcf = 0: off.
    lambda_dcf: NonNeg = 0.0
    dcf_psr_min: NonNeg = 10.0
    # Beyond the paper: the colour identity layer (companion/tracking/colour.py).  A box is TRACKING
    # only when the hue-saturation histogram of its inner part matches the start box's at least
    # colour_ratio_min times as well as the tracked frames so far did on average; else it is an
    # unconfirmed box (COASTING: the estimate follows it, no layer learns it).  0 = off.
    colour_ratio_min: Unit = 0.0
    # lambda_ekf when the tracker has had no gyro (None = lambda_ekf): on video without rate input
    # the constant-velocity prediction alone is a weak cue (companion eval --ablation shows it).
    lambda_ekf_no_gyro: NonNeg | None = None
    ekf: EkfConfig = EkfConfig()

    @model_validator(mode="after")
    def _every_field_acts(self) -> "TrackerConfig":
        """A field only another template backend reads, set to anything but its default, would be
        silently ignored: refuse it (a layer switched off -- backend "off", a weight 0 -- is not an
        error: the ablation switches layers off on any profile)."""
        unread = []
        if self.template_backend in ("csrt", "nanotrack"):
            unread += ["template_search_factor"]
        if self.template_backend == "nanotrack":
            unread += ["template_learn_rate"]
        if self.template_backend == "csrt":
            unread += ["template_min_conf"]
        if self.template_backend in ("ncc", "nanotrack"):
            unread += list(CSRT_PARAMS)
        if self.template_backend in ("ncc", "csrt"):
            unread += ["template_scale_alpha"]
        if self.template_backend in ("ncc", "csrt"):
            unread += ["template_weights_dir"]
        bad = [k for k in unread if getattr(self, k) != type(self).model_fields[k].default]
        if bad:
            raise ValueError(f"template_backend = {self.template_backend!r} ignores "
                             + ", ".join(f"tracker.{k}" for k in bad) + " (remove them, or pick the backend that reads them)")
        return self

    @model_validator(mode="after")
    def _nanotrack_needs_weights(self) -> "TrackerConfig":
        if self.template_backend == "nanotrack" and not self.template_weights_dir.strip():
            raise ValueError("template_backend = \"nanotrack\" needs template_weights_dir (the folder of its two ONNX files)")
        return self
