"""`companion campaign`: fly every scenario x seed and add them up.

Each flight is :func:`companion.sim.drivers.fly.fly` in a worker process (``--jobs N`` of them;
default :func:`default_jobs`: one per core for lockstep flights, 1 for real-time ones), into DIR/SCENARIO-seedN/ (its report.json, flight.png, logs, and flight.log: what it printed).
DIR/campaign.json (``{"runs": [...], "summary": {...}}``, :mod:`companion.sim.campaign`) is
rewritten after every flight, so a stopped campaign keeps what it flew; at the end DIR/summary.md
(the table, printed too) and DIR/plot-SCENARIO.png.  Exit 0 when every flight ran (whatever it
measured), 1 when one raised, 2 on bad arguments.
"""

from __future__ import annotations

import argparse
import os
import sys

DEFAULT_SCENARIOS = "park-run,distractors,occlusion,light,orbit,corridor"


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("campaign", help="fly scenarios x seeds in the simulator; campaign.json, summary.md, plots",
                       description="Flies every scenario for every seed (companion sim's flights, in worker "
                                   "processes) and writes DIR/campaign.json (runs + summary per scenario), "
                                   "DIR/summary.md and a plot per scenario.")
    p.add_argument("--scenarios", default=DEFAULT_SCENARIOS, help=f"comma-separated (default {DEFAULT_SCENARIOS})")
    p.add_argument("--seeds", default="0-9", help="N, N-M or a comma list of them (default 0-9)")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--perception", choices=("pipeline", "oracle"), default="pipeline")
    p.add_argument("--profile", default=None, help="indoor | outdoor | FILE (default: each scenario's own)")
    p.add_argument("--jobs", type=int, default=None,
                   help="flights at once, one worker process each (default: lockstep, this host's cores, at "
                        "most one per flight; realtime or --latency measured: 1, such a flight depends on the CPU it gets)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--duration", type=float, default=20.0, help="seconds of flight after OFFBOARD (default 20)")
    p.add_argument("--latency", choices=("model", "measured"), default="model", help="lockstep's latency model")
    p.add_argument("--set", action="append", default=[], metavar="dotted.field=VALUE",
                   help="a profile override for every flight (repeatable)")
    p.add_argument("--video", action="store_true", help="write each flight's track.mp4 (off: faster)")
    p.add_argument("--width", type=int, default=None, help="frame width (intrinsics scaled)")
    p.add_argument("--height", type=int, default=None, help="frame height")
    p.set_defaults(func=run)


def fly_one(job: dict) -> dict:
    """A worker's flight -> run entry (never raises: an exception becomes the entry's ``error``)."""
    import logging
    import traceback
    from pathlib import Path

    from companion.sim.campaign import run_entry
    from companion.sim.drivers.fly import fly

    out = Path(job["out_dir"])
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "flight.log", "w", encoding="utf-8") as log:
        def echo(*a):
            print(*a, file=log, flush=True)

        handler = logging.StreamHandler(log)  # the app's warnings go with the flight, not over the bar
        handler.setFormatter(logging.Formatter("%(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger()
        root.addHandler(handler)
        try:
            rep = fly(job["profile"], job["scenario"], job["seed"], clock=job["clock"], perception=job["perception"],
                      out_dir=str(out), duration_s=job["duration_s"], video=job["video"], width=job["width"],
                      height=job["height"], latency=job["latency"], overrides=job["overrides"], liveview=False,
                      echo=echo)
            err = None
        except BaseException as e:  # a flight that raised is a result, not the end of the campaign
            traceback.print_exc(file=log)
            rep, err = None, f"{type(e).__name__}: {e}"
        finally:
            root.removeHandler(handler)
    return run_entry(job["scenario"], job["seed"], job["profile"], job["clock"], job["perception"], rep, err)


class _Progress:
    """tqdm when installed, else a plain ``[k/N]`` counter; one line per finished flight either way."""

    def __init__(self, total: int):
        self.total, self.k = total, 0
        try:
            from tqdm import tqdm

            self.bar = tqdm(total=total, desc="campaign", unit="flight", file=sys.stderr, dynamic_ncols=True)
        except ImportError:
            self.bar = None

    def done(self, entry: dict) -> None:
        self.k += 1
        rep = entry.get("report") or {}
        if "error" in entry:
            what = f"ERROR {entry['error']}"
        else:
            what = (f"in view {rep.get('target_in_view_fraction')} tracked {rep.get('tracked_fraction')} "
                    f"IoU {rep.get('mean_iou')} false {rep.get('false_tracking_fraction')} "
                    f"final {rep.get('distance_m_final')} m{' COLLIDED' if rep.get('collided') else ''}")
        line = f"[{self.k}/{self.total}] {entry['scenario']} seed {entry['seed']}: {what}"
        if self.bar is not None:
            self.bar.write(line)
            self.bar.update(1)
        else:
            print(line, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _command_line(args) -> str:
    parts = ["companion campaign", f"--scenarios {args.scenarios}", f"--seeds {args.seeds}", f"--clock {args.clock}",
             f"--perception {args.perception}"]
    if args.profile:
        parts.append(f"--profile {args.profile}")
    parts.append(f"--jobs {args.jobs}")
    if args.duration != 20.0:
        parts.append(f"--duration {args.duration:g}")
    if args.latency != "model":
        parts.append(f"--latency {args.latency}")
    parts += [f"--set {s}" for s in args.set]
    if args.width:
        parts.append(f"--width {args.width} --height {args.height}")
    parts.append(f"--out {args.out}")
    return " ".join(parts)


def default_jobs(n_flights: int, clock: str = "lockstep", latency: str = "model") -> int:
    """``--jobs`` left out.  Lockstep: one worker per core this process may run on, at most one per
    flight -- a lockstep flight is the same flight whatever runs beside it (simulated time: the
    same report, truth and PX4 logs at --jobs 1 and 2), and one flight alone leaves part of the
    host idle (its detection chain is serial from frame to frame).  Real time, or lockstep with
    ``--latency measured``: 1 -- such a flight depends on the CPU it gets."""
    if clock != "lockstep" or latency != "model":
        return 1
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    return max(1, min(cores, int(n_flights)))


def _check(args) -> str | None:
    if args.jobs is not None and args.jobs < 1:
        return "--jobs must be >= 1"
    if args.duration <= 0:
        return "--duration must be > 0"
    if (args.width is None) != (args.height is None):
        return "give both --width and --height"
    if args.clock == "realtime" and args.latency != "model":
        return "--latency measured is lockstep's (a real-time flight measures itself)"
    return None


def run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    try:
        scenarios, overrides = _plan(args)
    except ValueError as e:
        print(f"companion campaign: {e}", file=sys.stderr)
        return 2
    except _BadProfile as e:
        print(str(e), file=sys.stderr)
        return 2
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(args, scenarios, overrides, out)
    if args.jobs is None:
        args.jobs = default_jobs(len(jobs), args.clock, args.latency)
    order = {(j["scenario"], j["seed"]): i for i, j in enumerate(jobs)}
    runs: list[dict] = []
    wall0 = time.perf_counter()
    print(f"companion campaign: {len(jobs)} flights ({', '.join(scenarios)} x seeds {args.seeds}), {args.clock}, "
          f"perception {args.perception}, {args.jobs} at once -> {out}", flush=True)
    progress = _Progress(len(jobs))
    interrupted = False
    try:
        _fly_all(jobs, args.jobs, lambda e: (runs.append(e), _save(out, runs, order), progress.done(e)))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        progress.close()
    summary = _save(out, runs, order)
    _write_summary(args, out, runs, summary, n_jobs=len(jobs), wall_s=time.perf_counter() - wall0)
    if interrupted:
        return 130
    return 1 if any("error" in r for r in runs) else 0


class _BadProfile(Exception):
    """A profile or ``--set`` that does not load: its error lines, printed once (not once a flight)."""


def _plan(args: argparse.Namespace) -> tuple[list[str], dict | None]:
    """The scenarios and the overrides, every profile the flights will use loaded once.  Raises
    ValueError (a bad argument) or _BadProfile."""
    from companion.commands.sim import parse_sets
    from companion.config import ProfileError, load_profile
    from companion.sim.campaign import parse_scenarios, parse_seeds
    from companion.sim.world.scenarios import SCENARIOS, default_profile

    why = _check(args)
    if why:
        raise ValueError(why)
    scenarios = parse_scenarios(args.scenarios, SCENARIOS)
    parse_seeds(args.seeds)
    overrides = parse_sets(args.set) or None
    try:
        for name in {args.profile or default_profile(s) for s in scenarios}:
            prof = load_profile(name)
            if overrides:
                prof.with_overrides(overrides)
    except ProfileError as e:
        raise _BadProfile("\n".join(e.lines())) from None
    return scenarios, overrides


def _jobs(args: argparse.Namespace, scenarios: list[str], overrides: dict | None, out) -> list[dict]:
    """One :func:`fly_one` job per scenario x seed, in the order the report lists them."""
    from companion.sim.campaign import flight_dir_name, parse_seeds
    from companion.sim.world.scenarios import default_profile

    return [{"scenario": sc, "seed": sd, "profile": args.profile or default_profile(sc), "clock": args.clock,
             "perception": args.perception, "out_dir": str(out / flight_dir_name(sc, sd)),
             "duration_s": args.duration, "video": args.video, "width": args.width, "height": args.height,
             "latency": args.latency, "overrides": overrides} for sc in scenarios for sd in parse_seeds(args.seeds)]


def _save(out, runs: list[dict], order: dict) -> dict:
    """campaign.json rewritten (atomically) with the flights so far, in plan order; returns the summary."""
    import json

    from companion.sim.campaign import summarize

    runs.sort(key=lambda r: order[(r["scenario"], r["seed"])])
    summary = summarize(runs)
    tmp = out / "campaign.json.tmp"
    tmp.write_text(json.dumps({"runs": runs, "summary": summary}, indent=1) + "\n", encoding="utf-8")
    tmp.replace(out / "campaign.json")
    return summary


def _write_summary(args: argparse.Namespace, out, runs: list[dict], summary: dict, *, n_jobs: int,
                   wall_s: float) -> None:
    """summary.md, the plots, and the table on stdout."""
    from companion.sim.campaign import summary_markdown, summary_table

    header = {"command": _command_line(args), "clock": args.clock, "perception": args.perception,
              "profile": args.profile or "each scenario's own", "seeds": args.seeds,
              "flights": f"{len(runs)} of {n_jobs}", "wall_time_s": round(wall_s, 1)}
    commit = next((r["report"].get("git_commit") for r in runs if r.get("report")), None)
    if commit:
        header["git_commit"] = commit
    (out / "summary.md").write_text(summary_markdown(summary, runs, header), encoding="utf-8")
    _plots(out, runs, f"{args.clock}, {args.perception}")
    print(summary_table(summary))
    print(f"campaign: {out}/campaign.json, {out}/summary.md, {out}/plot-*.png")


def _fly_all(jobs: list[dict], n_workers: int, on_done) -> None:
    """Every job through :func:`fly_one` in ``n_workers`` spawned processes (a fresh interpreter:
    no threads or torch state inherited); ``on_done(entry)`` in this process as each finishes."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from companion.sim.campaign import run_entry

    ex = ProcessPoolExecutor(max_workers=n_workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futs = {ex.submit(fly_one, j): j for j in jobs}
        for f in as_completed(futs):
            j = futs[f]
            try:
                entry = f.result()
            except BrokenProcessPool as e:  # a worker died (killed, out of memory): that flight failed
                entry = run_entry(j["scenario"], j["seed"], j["profile"], j["clock"], j["perception"], None,
                                  f"worker process died: {e}")
            on_done(entry)
    except BaseException:
        ex.shutdown(wait=False, cancel_futures=True)
        raise
    ex.shutdown(wait=True)


def _plots(out, runs: list[dict], title: str) -> None:
    from companion.sim.campaign import flight_dir_name
    from companion.sim.plots import campaign_png

    by: dict[str, list[dict]] = {}
    for r in runs:
        by.setdefault(r["scenario"], []).append(r)
    for sc, rs in by.items():
        logs = {r["seed"]: out / flight_dir_name(sc, r["seed"]) / "truth.jsonl" for r in rs}
        try:
            campaign_png(out / f"plot-{sc}.png", sc, rs, logs, title)
        except Exception as e:  # a plot must not lose the campaign
            print(f"  plot-{sc}.png failed: {e}", file=sys.stderr)
