"""Where a sweep's time went: the phases, core-seconds and occupancy ``gtpslam benchmark`` prints,
and the timing fields of an experiment record they are summed from."""

import math

import pytest

from gtpslam_env.benchmark import experiment as experiment_module
from gtpslam_env.benchmark import run_experiment
from gtpslam_env.benchmark.sweep import BenchmarkSpec
from gtpslam_env.benchmark.timing import EPISODE, REST, START, format_timing, sweep_timing


def _record(start, episode, walls, total, cpu):
    rows = [{"estimator": name, "wall_time": t} for name, t in walls.items()]
    timing = {"episode_time": episode, "total_time": total, "cpu_time": cpu, "start_time": start}
    return {"key": "k", "rows": rows, **timing}


def test_phases_are_means_per_experiment_and_the_rest_is_what_no_phase_claims():
    records = [
        _record(3.0, 0.4, {"a": 0.3, "b": 0.1}, 3.9, 3.5),  # a worker's first experiment: its start-up
        _record(0.0, 0.6, {"a": 0.5, "b": 0.3}, 1.5, 1.3),
    ]
    t = sweep_timing(records, elapsed=4.0, workers=2)
    assert list(t["phases"]) == [START, EPISODE, "a", "b", REST]  # estimators in row order, the rest last
    assert t["phases"][START] == pytest.approx(1.5)
    assert t["phases"][EPISODE] == pytest.approx(0.5)
    assert t["phases"]["a"] == pytest.approx(0.4) and t["phases"]["b"] == pytest.approx(0.2)
    assert t["phases"][REST] == pytest.approx((0.1 + 0.1) / 2)
    assert sum(t["phases"].values()) == pytest.approx(t["busy_s"] / 2)  # the phases add up to the wall time
    assert t["cpu_s"] == pytest.approx(4.8) and t["core_s_per_experiment"] == pytest.approx(2.4)
    assert t["occupancy"] == pytest.approx(5.4 / 8.0)


def test_failed_rows_and_records_of_older_code_count_as_zero():
    old = {"key": "k", "rows": [{"estimator": "a", "wall_time": 0.2}], "episode_time": 0.5}  # no totals yet
    failed = _record(0.0, 0.5, {"a": float("nan")}, 0.6, 0.6)
    t = sweep_timing([old, failed], elapsed=2.0, workers=1)
    assert t["phases"]["a"] == pytest.approx(0.1) and t["phases"][EPISODE] == pytest.approx(0.5)
    assert t["phases"][REST] == pytest.approx(0.05) and t["cpu_s"] == pytest.approx(0.6)
    assert all(math.isfinite(v) for v in t["phases"].values())


def test_nothing_run_is_nan_and_said_so():
    t = sweep_timing([], elapsed=0.5, workers=2)
    assert t["experiments"] == 0 and math.isnan(t["core_s_per_experiment"]) and math.isnan(t["occupancy"])
    assert format_timing(t) == "time: no experiment run in this call"


def test_the_printed_lines_carry_the_figures():
    t = sweep_timing([_record(1.0, 0.4, {"gtp-slam": 0.3}, 1.8, 1.6)], elapsed=2.0, workers=1)
    text = format_timing(t, summary_s=2.5)
    assert "1.6 CPU-s in the workers, 1.60 core-s an experiment" in text
    assert "busy 90 % of 2.0 s" in text
    assert "worker start-up 1.000, episode 0.400, gtp-slam 0.300, metrics and rows 0.100" in text
    assert "tables, intervals and figures: 2.5 s" in text


@pytest.mark.slow
def test_a_record_times_its_phases_and_only_a_processs_first_one_its_start_up(monkeypatch):
    monkeypatch.setattr(experiment_module, "_WARM", False)  # as in a fresh worker
    exp = BenchmarkSpec(noise=(0.2,), runs=2, estimators=("bundle-adjustment",)).experiments()
    first, second = run_experiment(exp[0]), run_experiment(exp[1])
    assert first["start_time"] > 0.0 and second["start_time"] == 0.0
    for rec in (first, second):
        inner = rec["start_time"] + rec["episode_time"] + sum(r["wall_time"] for r in rec["rows"])
        assert 0.0 < inner <= rec["total_time"]
        assert 0.0 < rec["cpu_time"]
    again = run_experiment(exp[0])  # the warm-up changes no result

    def cells(rec):  # NaN (a column the metrics do not report) compares equal to NaN here
        return [{k: "nan" if v != v else v for k, v in r.items() if k != "wall_time"} for r in rec["rows"]]

    assert cells(again) == cells(first)
