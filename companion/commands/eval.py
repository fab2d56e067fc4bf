"""`companion eval --dataset DIR [--trackers companion,csrt,...] [--init box|click|box,click] [--ablation] [--detector-cap] [--out DIR]`.

Runs the trackers over every annotated sequence in DIR (OTB or UAV123 layout) on the same decoded
frames and writes ``metrics.json``, ``summary.md``, ``success.png`` and ``precision.png`` (and
``render/<seq>.mp4`` with ``--render``).  Protocol: ``shared/data/sot/README.md`` (see
companion/eval/runner.py).  ``--init``: companion starts from the first annotated box (``box``,
the default: the OTB / UAV123 protocol every peer follows; row ``companion``) and / or from a click
at its centre (``click``, as the product starts; row ``companion-click``).  The ablation rows use
the first ``--init`` listed.  Real sequences carry no gyro: the companion EKF predicts without it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ALL_TRACKERS = "companion,csrt,kcf,mil,medianflow,nanotrack"
TEMPLATE_OFF = {"tracker.lambda_template": 0.0, "tracker.template_carry": False}
LEARNED_OFF = {"tracker.lambda_dcf": 0.0}
COLOUR_OFF = {"tracker.colour_ratio_min": 0.0}
PAPER_WEIGHTS = ((3, 0, 0), (3, 3, 0), (3, 0, 4), (3, 3, 4))


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="benchmark the tracker and OpenCV peers on annotated video")
    p.add_argument("--dataset", required=True, metavar="DIR", help="OTB (seq/img + groundtruth_rect.txt) or UAV123 layout")
    p.add_argument("--trackers", default=ALL_TRACKERS, help=f"comma-separated (default {ALL_TRACKERS})")
    p.add_argument("--init", default="box", metavar="box|click|box,click",
                   help="companion's start: the first annotated box (box, default; as the peers) and/or a click at its "
                        "centre (click; row companion-click); ablation rows use the first")
    p.add_argument("--ablation", action="store_true",
                   help="also rerun companion with (λ_IOU, λ_EKF, λ_MAP) = (3,0,0) (3,3,0) (3,0,4) (3,3,4) (the paper: "
                        "template, learned and colour layers off), the template layer off, the learned layer off, the colour layer "
                        "off (when the profile has it), and the detector cap")
    p.add_argument("--detector-cap", action="store_true", help="also run companion with the annotated box among the proposals")
    p.add_argument("--nanotrack-dir", metavar="DIR", help="folder with NanoTrack's backbone and head ONNX files")
    p.add_argument("--profile", default="indoor", help="profile name or file (tracker + perception settings)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="profile override, e.g. tracker.lambda_template=2 (JSON value); repeatable")
    p.add_argument("--sequences", help="comma-separated subset of sequence names")
    p.add_argument("--out", default="eval_out", metavar="DIR")
    p.add_argument("--render", action="store_true", help="write an annotated video per sequence")
    p.add_argument("--max-frames", type=int, default=0, metavar="N", help="use only the first N frames of each sequence")
    p.add_argument("--starts", type=int, default=1, metavar="K",
                   help="OTB's temporal robustness (TRE): run each sequence from K start frames (0, N/K, 2N/K, ...; "
                        "rows NAME@FRAME), means over all of them (default 1: one pass from the first frame)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


class _Bar:
    """tqdm when installed, else a one-line counter on stderr."""

    def __init__(self, total: int, disable: bool):
        self._tq = None
        self.n, self.total, self.disable = 0, total, disable
        if not disable:
            try:
                from tqdm import tqdm

                self._tq = tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)
            except ImportError:
                pass
        self._t = 0.0

    def set_description(self, s: str) -> None:
        self.desc = s
        if self._tq is not None:
            self._tq.set_description(s)

    def update(self, k: int) -> None:
        self.n += k
        if self._tq is not None:
            self._tq.update(k)
        elif not self.disable and (time.monotonic() - self._t > 0.5 or self.n == self.total):
            self._t = time.monotonic()
            print(f"\r{getattr(self, 'desc', '')} {self.n}/{self.total} frames", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._tq is not None:
            self._tq.close()
        elif not self.disable:
            print(file=sys.stderr)


def _parse_set(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, sep, v = it.partition("=")
        if not sep:
            raise ValueError(f"--set {it!r}: expected KEY=VALUE")
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


INIT_LABEL = {"box": "companion", "click": "companion-click"}


def parse_inits(text: str) -> list[str]:
    inits = [t.strip() for t in str(text).split(",") if t.strip()]
    bad = [t for t in inits if t not in INIT_LABEL]
    if not inits or bad or len(set(inits)) != len(inits):
        raise ValueError(f"--init {text!r}: expected box, click or box,click")
    return inits


def build_specs(trackers: list[str], ablation: bool, cap: bool, base_weights=None, inits=("box",), learned=False,
                colour=False):
    from companion.eval.runner import TrackerSpec

    specs = []
    first = inits[0]
    for t in trackers:
        if t == "companion":
            specs += [TrackerSpec(INIT_LABEL[i], "companion", init=i) for i in inits]
        else:
            specs.append(TrackerSpec(t, t))
    if ablation:
        for li, le, lm in PAPER_WEIGHTS:
            # the row's lambda_ekf holds on gyro-less video too (not the profile's lambda_ekf_no_gyro)
            o = {"tracker.lambda_iou": float(li), "tracker.lambda_ekf": float(le), "tracker.lambda_map": float(lm),
                 "tracker.lambda_ekf_no_gyro": float(le), **TEMPLATE_OFF, **LEARNED_OFF, **COLOUR_OFF}
            specs.append(TrackerSpec(f"companion({li},{le},{lm})", "companion", o, init=first))
        # (3,3,4) with both extra layers off is the paper's tracker for the shipped weights; each
        # extra layer also gets a run without it (the other one on)
        if learned or (base_weights is not None and tuple(base_weights) != (3.0, 3.0, 4.0)):
            specs.append(TrackerSpec("companion-template", "companion", dict(TEMPLATE_OFF), init=first))
        if learned:
            specs.append(TrackerSpec("companion-learned", "companion", dict(LEARNED_OFF), init=first))
        if colour:
            specs.append(TrackerSpec("companion-colour", "companion", dict(COLOUR_OFF), init=first))
    if ablation or cap:
        specs.append(TrackerSpec("companion+cap", "companion", {}, inject_truth=True, init=first))
    return specs


class _Refused(Exception):
    """A bad argument or an unusable part, found before any sequence runs: one line, exit 2."""


def run(args: argparse.Namespace) -> int:
    try:
        base, inits, seqs = _inputs(args)
        names = [t.strip() for t in args.trackers.split(",") if t.strip()]
        notes = _notes(args, base, inits, seqs)
        if "nanotrack" in names and not args.nanotrack_dir:
            names.remove("nanotrack")
            notes.append("nanotrack skipped: no --nanotrack-dir")
        t = base.tracker
        specs = build_specs(names, args.ablation, args.detector_cap, (t.lambda_iou, t.lambda_ekf, t.lambda_map), inits,
                            learned=t.lambda_dcf > 0, colour=t.colour_ratio_min > 0)
        peers, perception = _parts(args, base, specs)
    except _Refused as e:
        print(f"companion eval: {e}", file=sys.stderr)
        return 2
    for n in notes:
        print(n, file=sys.stderr)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = _run_all(args, base, seqs, specs, peers, perception)
    _write(args, out, seqs, results, notes)
    print((out / "summary.md").read_text())
    return 0


def _inputs(args: argparse.Namespace):
    """The profile (with ``--set``), the starts, the sequences (truncated, cut into TRE segments)."""
    from companion.config import ProfileError, load_profile
    from companion.eval.datasets import find_sequences

    try:
        base = load_profile(args.profile)
        inits = parse_inits(args.init)
        if args.starts < 1:
            raise ValueError(f"--starts {args.starts}: expected K >= 1")
        overrides = _parse_set(args.set)
        if overrides:
            base = base.with_overrides(overrides)
    except (ProfileError, ValueError) as e:
        raise _Refused(e) from None
    try:
        seqs = find_sequences(args.dataset, args.sequences.split(",") if args.sequences else None)
    except FileNotFoundError as e:
        raise _Refused(e) from None
    if not seqs:
        raise _Refused(f"no annotated sequences under {args.dataset}")
    seqs = [s.truncated(args.max_frames) for s in seqs]
    if args.starts > 1:
        seqs = [seg for s in seqs for seg in s.starts(args.starts)]
    return base, inits, seqs


def _notes(args: argparse.Namespace, base, inits: list[str], seqs) -> list[str]:
    """What summary.md says about the protocol of this run."""
    return [f"dataset {args.dataset}: {len(seqs)} sequences, {sum(len(s) for s in seqs)} frames"
            + (f" ({args.starts} start frames per sequence, OTB TRE: rows NAME@FRAME)" if args.starts > 1 else ""),
            f"profile {base.name} (perception backend {base.perception.backend})",
            "real sequences carry no gyro: the companion EKF predicts without rate input"
            + ("" if base.tracker.lambda_ekf_no_gyro is None else
               f" and scores with lambda_ekf = tracker.lambda_ekf_no_gyro = {base.tracker.lambda_ekf_no_gyro:g}"
               " (ablation rows: their own lambda_ekf)"),
            "peers start from the first annotated box; companion " + " and ".join(
                {"box": "from it too (row companion)",
                 "click": "from a click at its centre (row companion-click: its first box is the click start's)"}[i]
                for i in inits) + (f"; ablation rows: --init {inits[0]}" if args.ablation or args.detector_cap else ""),
            "false_tracking: share of the scored frames reported as tracked with IoU < 0.1; lost_recall: of the frames "
            "with IoU < 0.1 or no annotation (out of view), the share reported as coasting / lost (mean over the "
            "sequences that have one)"]


def _parts(args: argparse.Namespace, base, specs):
    """The OpenCV peers by row label, and companion's perception (None when no companion row): each
    built once before any sequence, so a missing peer or bad weights refuse the run at once."""
    from companion.eval.peers import OpenCvPeer, PeerUnavailable

    peers = {}
    for sp in specs:
        if sp.kind != "companion":
            try:
                peers[sp.label] = OpenCvPeer(sp.kind, args.nanotrack_dir)
            except PeerUnavailable as e:
                raise _Refused(e) from None
    if not any(sp.kind == "companion" for sp in specs):
        return peers, None
    from companion.tracking.template import TemplateError, build_template_layer

    try:  # a bad template layer (nanotrack weights) is a start-up error, not one per sequence
        for sp in specs:
            if sp.kind == "companion":
                build_template_layer((base.with_overrides(sp.overrides) if sp.overrides else base).tracker)
    except TemplateError as e:
        raise _Refused(f"tracker template layer: {e}") from None
    from companion.perception import PerceptionError, build_perception

    try:
        perception = build_perception(base)
    except PerceptionError as e:
        raise _Refused(f"perception: {e}") from None
    if getattr(perception, "detector", None) is not None:
        from companion.eval.runner import CachingDetector

        perception.detector = CachingDetector(perception.detector)
    return peers, perception


def _run_all(args: argparse.Namespace, base, seqs, specs, peers, perception) -> dict[str, dict]:
    """Every row on every sequence, on the same decoded frames: {sequence: {row label: result}}."""
    from companion.eval.runner import CompanionAdapter, run_tracker_on_sequence

    bar = _Bar(sum(len(s) for s in seqs) * len(specs), args.no_progress)
    results: dict[str, dict] = {}
    try:
        for seq in seqs:
            t0 = time.perf_counter()
            images = [seq.image(i) for i in range(len(seq))]
            decode_s = time.perf_counter() - t0
            per = results.setdefault(seq.name, {})
            if perception is not None and hasattr(getattr(perception, "detector", None), "clear"):
                perception.detector.clear()
            for sp in specs:
                bar.set_description(f"{seq.name}:{sp.label}")
                if sp.kind == "companion":
                    prof = base.with_overrides(sp.overrides) if sp.overrides else base
                    adapter = CompanionAdapter(prof, perception, inject_truth=sp.inject_truth, init=sp.init)
                    try:
                        per[sp.label] = run_tracker_on_sequence(adapter, seq, images, decode_s, bar)
                    finally:
                        adapter.close()
                else:
                    per[sp.label] = run_tracker_on_sequence(peers[sp.label], seq, images, decode_s, bar)
            del images
    finally:
        bar.close()
    return results


def _write(args: argparse.Namespace, out: Path, seqs, results: dict[str, dict], notes: list[str]) -> None:
    """metrics.json, summary.md, the success and precision plots (and the renders with --render)."""
    from companion.eval.plots import precision_plot, success_plot
    from companion.eval.runner import summarise
    from companion.eval.summary import write_summary

    summary = summarise(results)
    summary["notes"] = notes
    summary["command"] = " ".join(sys.argv)
    (out / "metrics.json").write_text(json.dumps(summary, indent=1))
    write_summary(out / "summary.md", summary, notes)
    success_plot(summary["mean"], out / "success.png")
    precision_plot(summary["mean"], out / "precision.png")
    if args.render:
        from companion.eval.render import render_sequence

        (out / "render").mkdir(exist_ok=True)
        for seq in seqs:
            render_sequence(seq, results[seq.name], out / "render" / f"{seq.name}.mp4", fps=seq.fps)
