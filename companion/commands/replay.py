"""`companion replay DIR [--profile P] [--out OUT] [--render]`: re-run perception + tracking on a recording.

Writes what `companion eval` writes (metrics.json, summary.md, success.png, precision.png and, with
--render, render/NAME.mp4) in OUT/vs_live/ (the live tracker's boxes as the annotation) and, when the
recording has the simulator's truth, OUT/vs_truth/ (replay and live against it); plus
OUT/replay.json (agreement with the live run, counts) and OUT/boxes.csv (every frame's boxes);
with --render the replayed frames as files in OUT/frames/.
OUT defaults to DIR/replay.  Exit 0 when something was replayed, 2 on a bad recording or profile.
"""

from __future__ import annotations

import argparse
import json
import sys


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("replay", help="re-run perception and tracking on a flight recording (--record DIR)")
    p.add_argument("dir", metavar="DIR", help="a recording: the --record directory (flight-*.mcap) or one .mcap file")
    p.add_argument("--profile", default=None, help="replay with this profile (default: the recording's own)")
    p.add_argument("--out", default=None, help="output folder (default DIR/replay)")
    p.add_argument("--render", action="store_true", help="also write the annotated videos (render/NAME.mp4, as companion eval)")
    p.set_defaults(func=main)


def main(args: argparse.Namespace) -> int:
    from companion.config import ProfileError, load_profile
    from companion.eval.replay import ReplayError, run_replay

    try:
        prof = load_profile(args.profile) if args.profile else None
        m = run_replay(args.dir, prof, args.out, render=args.render)
    except ProfileError as e:
        print("\n".join(e.lines()), file=sys.stderr)
        return 2
    except ReplayError as e:
        print(f"companion replay: {e}", file=sys.stderr)
        return 2
    summary = {k: m.get(k) for k in ("replayed", "image_events", "torn_lines", "closed", "profile", "perception", "out_dir")}
    summary["agreement"] = m.get("agreement")
    for key in ("replay_vs_live", "replay_vs_truth", "live_vs_truth"):
        if key in m:
            summary[key] = {k: round(m[key][k], 4) for k in ("success_auc", "precision_20px", "mean_iou")}
    print(json.dumps(summary, indent=1))
    return 0 if m.get("replayed") else 2
