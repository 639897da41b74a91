"""The estimator speed command: one row per (σ, estimator), the fastest of the repeats."""

from __future__ import annotations

import pytest

from gtpslam_env.speed import estimators as speed


def test_measure_keeps_the_fastest_of_the_repeats_per_episode(monkeypatch):
    import estimators

    times = iter([5.0, 0.5, 0.7, 3.0])  # warm-up, then episode 0 three times (the fastest is 0.5 s)
    real = estimators.make

    def timed(name, **options):
        est = real(name, **options)
        estimate = est.estimate

        def wrapped(problem):
            e = estimate(problem)
            object.__setattr__(e.diagnostics, "wall_time", next(times))
            return e

        est.estimate = wrapped
        return est

    monkeypatch.setattr(estimators, "make", timed)
    rows = speed.measure(["bundle-adjustment"], [0.1], seeds=1, config={"horizon": 20}, repeats=3)
    assert len(rows) == 1
    row = rows[0]
    assert row["estimator"] == "bundle-adjustment" and row["noise_std"] == 0.1
    assert row["wall_time"] == 0.5 and row["cpu_time"] > 0
    assert row["lm_iterations"] >= 1 and row["position"] > 0


def test_measure_rejects_no_repeats():
    with pytest.raises(ValueError, match="repeats must be >= 1, got 0"):
        speed.measure(["bundle-adjustment"], [0.1], seeds=1, repeats=0)


def test_measure_reports_the_phases_of_the_game_estimators():
    rows = speed.measure(
        ["potential:start_method=fixed-point", "bundle-adjustment"], [0.1], seeds=1, config={"horizon": 20}
    )
    by_name = {r["estimator"]: r for r in rows}
    phases = by_name["potential:start_method=fixed-point"]["phases"]
    assert list(phases) == ["prediction", "first_solve", "fixed_point"]
    assert all(v > 0 for v in phases.values())
    assert by_name["bundle-adjustment"]["phases"] == {}
    table = speed.format_phases(rows)
    assert "potential" in table and "first_solve" in table and "bundle-adjustment" not in table


def test_ratio_to_bundle_adjustment_is_per_noise_level():
    rows = [
        {"noise_std": 0.1, "estimator": "gtp-slam", "cpu_time": 0.6},
        {"noise_std": 0.1, "estimator": "bundle-adjustment", "cpu_time": 0.2},
        {"noise_std": 0.5, "estimator": "gtp-slam", "cpu_time": 0.9},
    ]
    ratios = speed.ratio_to(rows)
    assert ratios[:2] == pytest.approx([3.0, 1.0])
    assert ratios[2] != ratios[2]  # NaN: no bundle adjustment at σ 0.5


def test_measure_reports_the_newton_start_loop_as_one_phase():
    # the default runs the Newton loop: the same phases as naming it
    rows = speed.measure(["potential", "potential:start_method=newton"], [0.1], seeds=1, config={"horizon": 20})
    for row in rows:
        assert list(row["phases"]) == ["fixed_point"] and row["lm_iterations"] >= 1
