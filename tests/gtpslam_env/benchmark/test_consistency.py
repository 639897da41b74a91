"""The benchmark's consistency columns: the covariances flag, NEES per row, ANEES with its χ²
bounds in the summary, the consistency figure, and rows that survive broken covariances."""

from __future__ import annotations

import math

import numpy as np
import pytest

import agents
import estimators
from estimators import registry
from estimators.base import Covariances
from gtpslam_env import cli
from gtpslam_env.benchmark import (
    COVARIANCE_ESTIMATORS,
    DEFAULT_ESTIMATORS,
    MATCHED,
    BenchmarkSpec,
    read_table,
    run_benchmark,
)
from gtpslam_env.metrics import anees_bounds


@pytest.fixture
def own_registry(monkeypatch):
    """Registrations made by a test stay in that test."""
    monkeypatch.setattr(registry, "_registered", dict(registry._registered))


def _parse(*argv):
    return cli.benchmark.benchmark_spec(cli.build_parser().parse_args(["benchmark", *argv]))


@pytest.mark.slow
def test_the_flag_reaches_the_estimators_that_take_it():
    spec = BenchmarkSpec(
        noise=(0.2,),
        runs=1,
        estimators=("gtp-slam", "prediction", "bundle-adjustment:covariances=false"),
        covariances=True,
    )
    options = {label: opts for label, _, opts in spec.estimator_entries()}
    assert options["gtp-slam"] == {"covariances": True}
    assert options["prediction"] == {}  # it has no covariances option
    assert options["bundle-adjustment:covariances=false"] == {"covariances": False}  # the spec wins
    off = BenchmarkSpec(noise=(0.2,), runs=1, estimators=("gtp-slam",))
    assert off.estimator_entries()[0][2] == {}
    assert (
        off.fingerprint()
        != BenchmarkSpec(noise=(0.2,), runs=1, estimators=("gtp-slam",), covariances=True).fingerprint()
    )


def test_cli_flag_and_matched_preset():
    assert _parse().covariances is False and _parse().estimators == DEFAULT_ESTIMATORS
    assert _parse("--covariances").covariances is True
    matched = _parse("--preset", "matched")
    assert matched.covariances is True and matched.estimators == COVARIANCE_ESTIMATORS
    assert matched.config == MATCHED and matched.noise == (0.05, 0.2, 0.5) and matched.runs == 50
    assert _parse("--preset", "matched", "--estimators", "potential").estimators == ("potential",)


@pytest.mark.slow
def test_matched_sweep_writes_nees_anees_and_the_consistency_figure(tmp_path):
    config = {**MATCHED, "horizon": 30}
    spec = BenchmarkSpec.preset("matched", noise=(0.2,), runs=3, config=config)
    result = run_benchmark(spec, tmp_path / "m", progress=False)
    rows = read_table(tmp_path / "m" / "results.csv")
    assert {r["estimator"] for r in rows} == set(COVARIANCE_ESTIMATORS)
    for r in rows:
        assert r["status"] == "ok" and r["nees_note"] == ""
        assert math.isfinite(r["nees_position"]) and math.isfinite(r["nees_landmark"])
        assert r["covariance_time"] > 0
    summary = read_table(tmp_path / "m" / "summary.csv")
    low, high = anees_bounds(3, 2)
    for s in summary:
        assert s["anees_position_runs"] == 3 and s["anees_landmark_runs"] == 3
        assert (s["anees_position_low"], s["anees_position_high"]) == pytest.approx((low, high))
        mine = [r["nees_position"] for r in rows if r["estimator"] == s["estimator"]]
        assert s["anees_position"] == pytest.approx(np.mean(mine) / 2)
    assert (tmp_path / "m" / "consistency.png").stat().st_size > 0
    assert (tmp_path / "m" / "consistency.svg").stat().st_size > 0
    assert "consistency_png" in result["paths"]
    assert "Consistency: ANEES" in (tmp_path / "m" / "summary.md").read_text()


@pytest.mark.slow
def test_without_covariances_the_columns_are_nan_and_there_is_no_figure(tmp_path):
    spec = BenchmarkSpec(noise=(0.2,), runs=1, estimators=("bundle-adjustment",), config={"horizon": 20})
    run_benchmark(spec, tmp_path / "o", progress=False)
    (row,) = read_table(tmp_path / "o" / "results.csv")
    assert math.isnan(row["nees_position"]) and math.isnan(row["covariance_time"]) and row["nees_note"] == ""
    (s,) = read_table(tmp_path / "o" / "summary.csv")
    assert math.isnan(s["anees_position"]) and s["anees_position_runs"] == 0
    assert not (tmp_path / "o" / "consistency.png").exists()


@pytest.mark.slow
def test_broken_covariances_give_nan_with_the_reason_and_the_sweep_goes_on(tmp_path, own_registry, monkeypatch):
    logs = []
    real = agents.play_episode

    def recording(config=None, seed=0, **kwargs):
        logs.append(real(config=config, seed=seed, **kwargs))
        return logs[-1]

    def truth_with(cov_states, issue):
        class Plugin:
            options: dict = {}

            def estimate(self, problem):
                log = logs[-1]
                diag = estimators.Diagnostics(True, 0.0, extra={"covariance_issue": issue})
                m = problem.n_landmarks
                cov = Covariances(cov_states(log.states.shape[:2]), np.tile(np.eye(2), (m, 1, 1)))
                return estimators.Estimate(log.states, log.controls, log.landmarks[problem.landmark_ids], diag, cov)

        return Plugin

    indefinite = np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    estimators.register("indefinite-test", truth_with(lambda s: np.tile(indefinite, (*s, 1, 1)), "made up"))
    estimators.register("misshapen-test", truth_with(lambda s: np.zeros((*s, 2, 2)), ""))
    monkeypatch.setattr(agents, "play_episode", recording)
    spec = BenchmarkSpec(noise=(0.2,), runs=1, estimators=("indefinite-test", "misshapen-test"), config={"horizon": 10})
    run_benchmark(spec, tmp_path / "b", progress=False)
    rows = {r["estimator"]: r for r in read_table(tmp_path / "b" / "results.csv")}
    bad = rows["indefinite-test"]
    assert bad["status"] == "ok" and math.isnan(bad["nees_position"])
    assert bad["nees_note"].startswith("made up; ") and "not positive definite" in bad["nees_note"]
    assert bad["nees_landmark"] == pytest.approx(0.0)  # the truth's landmarks with unit covariance
    odd = rows["misshapen-test"]
    assert odd["status"] == "ok" and math.isnan(odd["nees_position"])
    assert odd["nees_note"].startswith("NEES not computed: ValueError")
    assert math.isfinite(odd["position"])  # the RMSE of the row is kept
