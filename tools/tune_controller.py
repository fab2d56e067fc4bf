"""Controller tuning on the lockstep simulator: a grid of profile overrides over seeds, one table.

    python tools/tune_controller.py --scenario corridor --sweep controller.standoff.gain_size_mps2=2,3,4 --seeds 0-4
    python tools/tune_controller.py --scenario park-run --set controller.kp_phi=0.004 --perception pipeline

Every flight is ``companion.sim.drivers.fly.fly(..., clock="lockstep")``: the rotorpy vehicle under
the PX4 emulation, the synthetic camera at ``camera.rate_hz``, the real tracker and controller on
simulated time (the oracle box by default: control alone; ``--perception pipeline`` for the
embedded detector).  One vehicle model for tuning and for flying; results do not depend on the
host's speed.  Prints one JSON line per flight and a mean per setting (seeds 0-N, never one flight).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.commands.sim import parse_sets  # noqa: E402
from companion.sim.campaign import parse_seeds  # noqa: E402
from companion.sim.drivers.fly import fly  # noqa: E402

KEYS = ("target_in_view_fraction", "tracked_fraction", "mean_iou", "distance_m_min", "distance_m_final",
        "speed_mps_max", "image_error_px_median", "collided")


def _grid(sweeps: list[str]) -> list[dict]:
    axes = []
    for s in sweeps:
        key, _, vals = s.partition("=")
        axes.append([(key, json.loads(v) if v[:1] in "-0123456789[{tf\"" else v) for v in vals.split(",")])
    return [dict(c) for c in itertools.product(*axes)] if axes else [{}]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenario", default="park-run")
    ap.add_argument("--profile", default=None, help="default: the scenario's")
    ap.add_argument("--perception", choices=("oracle", "pipeline"), default="oracle")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,3,7")
    ap.add_argument("--set", action="append", default=[], metavar="dotted.field=VALUE", help="fixed override")
    ap.add_argument("--sweep", action="append", default=[], metavar="dotted.field=V1,V2,...", help="a grid axis")
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=272)
    ap.add_argument("--out", default=None, help="keep each flight's outputs here (default: a temporary folder)")
    a = ap.parse_args(argv)
    fixed = parse_sets(a.set)
    out_root = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="tune-"))
    rows = []
    for setting in _grid(a.sweep):
        reps = []
        for seed in parse_seeds(a.seeds):
            tag = "_".join(f"{k.rsplit('.', 1)[-1]}={v}" for k, v in setting.items()) or "base"
            rep = fly(a.profile, a.scenario, seed, perception=a.perception, duration_s=a.duration, video=False,
                      width=a.width, height=a.height, overrides={**fixed, **setting},
                      out_dir=out_root / f"{tag}_seed{seed}", echo=lambda *x: None)
            row = {"setting": setting, "seed": seed, **{k: rep.get(k) for k in KEYS}}
            print(json.dumps(row), flush=True)
            reps.append(rep)
        mean = {k: round(sum(float(r.get(k) or 0) for r in reps) / len(reps), 3) for k in KEYS}
        rows.append((setting, mean))
    print("\nmean over seeds", a.seeds)
    for setting, mean in rows:
        print(json.dumps({"setting": setting, **mean}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
