"""gtpslam speed plan-deviation: the plan-deviation model's per-run cost against gtp-slam's."""

from __future__ import annotations

import csv

import pytest

from gtpslam_env.speed.plan_deviation import CASES, main, measure, ratios, write_csv


def _row(run, estimator, cpu, case="feedback", sigma=0.5):
    return {"case": case, "noise_std": sigma, "run": run, "estimator": estimator, "cpu_time": cpu}


def test_ratios_are_per_run_on_the_same_episode():
    rows = [
        _row(0, "gtp-slam", 1.0),
        _row(0, "pd", 3.0),
        _row(1, "gtp-slam", 2.0),
        _row(1, "pd", 2.0),
        _row(2, "gtp-slam", 1.0),
        _row(2, "pd", 10.0),
        _row(0, "pd", 5.0, sigma=0.05),  # no yardstick at this σ: no line
    ]
    (line,) = ratios(rows, "pd", "gtp-slam")
    assert "median 3.00x, max 10.00x (3 runs)" in line and line.startswith("feedback    0.50")


def test_bad_counts_are_refused(capsys):
    with pytest.raises(SystemExit):
        main(["--runs", "0"])
    assert "--runs must be >= 1, got 0" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--cases", "dense"])
    assert "invalid choice: 'dense'" in capsys.readouterr().err


def test_the_cases_are_the_committed_sweeps_worlds():
    assert CASES["feedback"][1] == CASES["overtaking"][1] == "feedback"
    assert CASES["sparse"][1] == "open-loop" and CASES["sparse"][0]["vehicle_sensing_range"] == 15.0
    assert CASES["overtaking"][0] == {"scenario": "overtaking"}


def test_csv_keeps_specs_with_commas(tmp_path):
    rows = [_row(0, "gtp-slam:model=plan-deviation,drivers=feedback", 1.5)]
    write_csv(tmp_path / "r.csv", rows)
    (back,) = csv.DictReader(open(tmp_path / "r.csv"))
    assert back["estimator"] == "gtp-slam:model=plan-deviation,drivers=feedback" and float(back["cpu_time"]) == 1.5


@pytest.mark.slow
def test_measure_runs_the_benchmark_s_episode(capsys):
    from estimators.plan_deviation import clear_plan_cache

    clear_plan_cache()
    (row,) = measure(["feedback"], [0], ["gtp-slam:model=plan-deviation"], noise=[0.05])
    assert row["seed"] == 50811456  # run 0 at σ 0.05 of examples/plan_deviation/consistency-feedback20-law
    assert row["cpu_time"] > 0 and row["converged"] and row["flag_passes"] == 1
    assert row["position"] == pytest.approx(0.048887859190146404, abs=1e-6)
    assert "gtp-slam:model=plan-deviation" in capsys.readouterr().out
