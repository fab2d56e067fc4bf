"""`companion campaign`: the seed / scenario lists, the summary arithmetic, and a tiny real campaign
(oracle, short flights, worker processes) whose campaign.json, summary.md and plots are checked."""

import json

import pytest

from companion.cli import main
from companion.sim.campaign import (SUMMARY_FIELDS, parse_scenarios, parse_seeds, run_entry, summarize,
                                    summary_markdown, summary_table)

RUN_KEYS = {"scenario", "seed", "profile", "clock", "perception", "report"}


def test_parse_seeds():
    assert parse_seeds("0-9") == list(range(10))
    assert parse_seeds("3") == [3]
    assert parse_seeds("0,3,5-7,3") == [0, 3, 5, 6, 7]
    for bad in ("", "a", "5-2", "-1", "1,,2", "1-x"):
        with pytest.raises(ValueError):
            parse_seeds(bad)


def test_parse_scenarios():
    known = ("corridor", "park-run")
    assert parse_scenarios("park-run, corridor,park-run", known) == ["park-run", "corridor"]
    with pytest.raises(ValueError, match="unknown orbitt"):
        parse_scenarios("orbitt", known)
    with pytest.raises(ValueError):
        parse_scenarios(" , ", known)


def _rep(tf, iou, inv, ft, dfin, collided=False):
    return {"tracked_fraction": tf, "mean_iou": iou, "target_in_view_fraction": inv, "false_tracking_fraction": ft,
            "distance_m_final": dfin, "collided": collided, "end_state": {"app": "DONE", "px4_mode": "HOLD"}}


def test_summary_per_scenario():
    runs = [run_entry("park-run", 0, "outdoor", "lockstep", "pipeline", _rep(0.9, 0.6, 1.0, 0.0, 7.0)),
            run_entry("park-run", 1, "outdoor", "lockstep", "pipeline", _rep(0.5, 0.2, 0.8, 0.3, 20.0, True)),
            run_entry("park-run", 2, "outdoor", "lockstep", "pipeline", _rep(1.0, 0.7, 0.9, 0.01, 6.0)),
            run_entry("corridor", 0, "indoor", "lockstep", "pipeline", None, "RuntimeError: boom")]
    s = summarize(runs)
    assert list(s) == ["park-run", "corridor"]
    p = s["park-run"]
    assert set(p) == set(SUMMARY_FIELDS)
    assert p["flights"] == 3 and p["collisions"] == 1
    assert p["tracked_fraction_min"] == 0.5 and p["tracked_fraction_median"] == 0.9
    assert p["mean_iou_median"] == 0.6 and p["target_in_view_fraction_min"] == 0.8
    assert p["false_tracking_max"] == 0.3 and p["distance_m_final_median"] == 7.0
    c = s["corridor"]  # a flight that raised: counted, in no metric
    assert c["flights"] == 1 and c["failed"] == 1 and c["tracked_fraction_min"] is None and c["collisions"] == 0
    table = summary_table(s)
    assert table.splitlines()[0].startswith("| scenario | flights | in view min |")
    assert "| park-run | 3 | 0.800 | 0.500 | 0.900 | 0.600 | 0.300 | 1 | 7.000 |" in table
    assert "| corridor | 1 (1 failed) |" in table
    md = summary_markdown(s, runs, {"command": "companion campaign ..."})
    assert "| corridor | 0 |" in md and "error: RuntimeError: boom" in md


def test_tiny_campaign_writes_the_schema(tmp_path, capsys):
    out = tmp_path / "c"
    rc = main(["campaign", "--scenarios", "park-run", "--seeds", "0-1", "--perception", "oracle", "--duration", "0.5",
               "--jobs", "1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "| park-run | 2 |" in printed
    doc = json.loads((out / "campaign.json").read_text())
    assert set(doc) == {"runs", "summary"}
    assert [(r["scenario"], r["seed"]) for r in doc["runs"]] == [("park-run", 0), ("park-run", 1)]
    for r in doc["runs"]:
        assert set(r) == RUN_KEYS
        assert (r["profile"], r["clock"], r["perception"]) == ("outdoor", "lockstep", "oracle")
        on_disk = json.loads((out / f"park-run-seed{r['seed']}" / "report.json").read_text())
        assert r["report"] == on_disk and r["report"]["engaged"]
        assert (out / f"park-run-seed{r['seed']}" / "flight.log").read_text()
    s = doc["summary"]["park-run"]
    assert set(s) == set(SUMMARY_FIELDS) and s["flights"] == 2 and s["collisions"] == 0
    assert s["target_in_view_fraction_min"] == 1.0
    md = (out / "summary.md").read_text()
    assert "| scenario | flights |" in md and "| park-run | 0 |" in md and "| park-run | 1 |" in md
    assert (out / "plot-park-run.png").stat().st_size > 1000


@pytest.mark.parametrize("argv,why", [
    (["--seeds", "3-1"], "seeds"), (["--scenarios", "moon"], "unknown moon"), (["--jobs", "0"], "--jobs"),
    (["--set", "controller.mode=banana"], "controller.mode"), (["--width", "320"], "both"),
])
def test_bad_arguments_exit_2(tmp_path, capsys, argv, why):
    assert main(["campaign", "--out", str(tmp_path / "x"), *argv]) == 2
    assert why in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_default_jobs_is_the_cores_at_most_the_flights(monkeypatch):
    import companion.commands.campaign as cc

    monkeypatch.setattr(cc.os, "sched_getaffinity", lambda pid: {0, 1}, raising=False)
    assert cc.default_jobs(60) == 2 and cc.default_jobs(1) == 1
    monkeypatch.setattr(cc.os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert cc.default_jobs(60) == 16 and cc.default_jobs(4) == 4
    assert cc.default_jobs(60, "realtime") == 1  # a real-time flight depends on the CPU it gets
    assert cc.default_jobs(60, "lockstep", "measured") == 1  # so does a measured-latency one
    monkeypatch.delattr(cc.os, "sched_getaffinity", raising=False)
    monkeypatch.setattr(cc.os, "cpu_count", lambda: None)
    assert cc.default_jobs(60) == 1
    import argparse

    sub = argparse.ArgumentParser().add_subparsers()
    cc.register(sub)
    args = sub.choices["campaign"].parse_args(["--out", "x"])
    assert args.jobs is None  # resolved by run() from the flights and the cores
