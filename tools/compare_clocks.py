"""Lockstep vs real time, side by side: the same scenarios and seeds flown on both clocks.

    nice -n 10 python tools/compare_clocks.py --out runs/clocks --scenarios park-run,distractors,corridor \\
        --seeds 0-4 --perception pipeline --clocks lockstep,realtime

Each flight is ``companion.sim.drivers.fly.fly``; its report lands in OUT/CLOCK/SCENARIO-sSEED/ and a
row in OUT/rows.jsonl (flights already there are not flown again, so the tool resumes).  At the
end (or with ``--table`` alone) it prints a markdown table: per scenario and clock, the mean and
the spread over seeds of the fields that say whether it followed, with the host's load average
while the flights ran.  Real-time flights raise this process to nice -10 first, as
``companion sim --clock realtime`` does (the peer raises itself too): their numbers are the
product's at its deployed priority.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.sim.campaign import parse_seeds  # noqa: E402

FIELDS = ("target_in_view_fraction", "tracked_fraction", "mean_iou", "distance_m_final", "distance_m_min",
          "collided", "offboard_time_fraction", "perception_rate_hz", "perception_latency_s", "real_time_factor",
          "simulated_s_per_cpu_s")


def _table(rows: list[dict]) -> str:
    import numpy as np

    lines = ["| scenario | clock | flights | " + " | ".join(FIELDS) + " | load (1 min, mean) |",
             "|---" * (len(FIELDS) + 4) + "|"]
    keys = sorted({(r["scenario"], r["clock"]) for r in rows})
    for sc, clk in keys:
        rs = [r for r in rows if r["scenario"] == sc and r["clock"] == clk]
        cells = []
        for f in FIELDS:
            v = [float(r[f]) for r in rs if r.get(f) is not None]
            if not v:
                cells.append("-")
            elif f == "collided":
                cells.append(f"{int(sum(v))}/{len(v)}")
            else:
                cells.append(f"{np.mean(v):.3g} ({min(v):.3g}-{max(v):.3g})")
        load = np.mean([r["load_1min"] for r in rs])
        lines.append(f"| {sc} | {clk} | {len(rs)} (seeds {','.join(str(r['seed']) for r in rs)}) | "
                     + " | ".join(cells) + f" | {load:.1f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--scenarios", default="park-run,distractors,corridor")
    ap.add_argument("--seeds", default="0-4")
    ap.add_argument("--clocks", default="lockstep,realtime")
    ap.add_argument("--perception", choices=("pipeline", "oracle"), default="pipeline")
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--width", type=int, default=None, help="frame width (default: the profile's)")
    ap.add_argument("--height", type=int, default=None)
    ap.add_argument("--table", action="store_true", help="only print the table of what is there")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows_path = out / "rows.jsonl"
    rows = [json.loads(x) for x in rows_path.read_text().splitlines()] if rows_path.exists() else []
    if not a.table:
        from companion.sim.drivers.fly import fly

        done = {(r["scenario"], r["clock"], r["seed"]) for r in rows}
        for clock in a.clocks.split(","):
            for sc in a.scenarios.split(","):
                for seed in parse_seeds(a.seeds):
                    if (sc, clock, seed) in done:
                        continue
                    d = out / clock / f"{sc}-s{seed}"
                    if clock == "realtime":  # as `companion sim --clock realtime` does (the unit's Nice=-10)
                        try:
                            os.setpriority(os.PRIO_PROCESS, 0, -10)
                        except OSError:
                            pass
                    l0, t0 = os.getloadavg()[0], time.time()
                    rep = fly(None, sc, seed, clock=clock, perception=a.perception, out_dir=d, duration_s=a.duration,
                              video=False, liveview=False, width=a.width, height=a.height, echo=lambda *x: None)
                    row = {"scenario": sc, "clock": clock, "seed": seed, "wall_s": round(time.time() - t0, 1),
                           "load_1min": round((l0 + os.getloadavg()[0]) / 2, 1), "git_commit": rep.get("git_commit"),
                           **{f: rep.get(f) for f in FIELDS}}
                    with open(rows_path, "a") as f:
                        f.write(json.dumps(row) + "\n")
                    rows.append(row)
                    print(json.dumps(row), flush=True)
    print(_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
