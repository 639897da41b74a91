"""Online estimators in the benchmark: run through estimators.run on each episode's log, with the
final and filtered RMSE and the update latencies in their rows and in the summary."""

import math

import numpy as np
import pytest

import agents
import estimators
from gtpslam_env.benchmark import BenchmarkError, BenchmarkSpec, read_table, run_benchmark
from gtpslam_env.benchmark.experiment import ONLINE_COLUMNS
from gtpslam_env.metrics import rmse
from tests.helpers import register_dead_reckoning_online

NAME = register_dead_reckoning_online()

FAILING = f"{NAME}:fail_steps=[3]"


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("online-benchmark")
    spec = BenchmarkSpec(noise=(0.2,), runs=2, estimators=(NAME, FAILING, "prediction"))
    result = run_benchmark(spec, out, workers=1, progress=False)  # one process: NAME is registered here only
    return spec, result


@pytest.mark.slow
def test_online_rows_hold_the_final_and_filtered_rmse_and_latencies(sweep):
    spec, result = sweep
    records = result["result"].records
    assert len(records) == 2
    for record, exp in zip(records, spec.experiments(), strict=True):
        rows = {row["estimator"]: row for row in record["rows"]}
        log = agents.play_episode(config=exp.config, seed=exp.seed)  # the experiment's episode again
        run = estimators.run(NAME, log).online
        final, filtered = rmse(run.estimate, log), rmse(_States(run.filtered), log)
        row = rows[NAME]
        assert row["status"] == "ok" and row["error"] == ""
        for column in ("position", "ego_position", "heading", "landmark"):
            assert row[column] == pytest.approx(final[column], rel=1e-12)
        for column in ("position", "ego_position", "heading"):
            assert row[f"filtered_{column}"] == pytest.approx(filtered[column], rel=1e-12)
        assert 0.0 < row["latency_median"] <= row["latency_p95"] and row["failed_updates"] == 0
        # a failed update is counted and the run goes on to a final estimate
        assert rows[FAILING]["status"] == "ok" and rows[FAILING]["failed_updates"] == 1
        # batch estimators have no online columns
        assert all(math.isnan(rows["prediction"][c]) for c in ONLINE_COLUMNS)


class _States:
    def __init__(self, states):
        self.states, self.landmarks = np.asarray(states), None


@pytest.mark.slow
def test_the_outputs_carry_the_online_columns(sweep):
    _, result = sweep
    paths = result["paths"]
    results = read_table(paths["results"])
    assert all(c in results[0] for c in ONLINE_COLUMNS)
    summary = {r["estimator"]: r for r in read_table(paths["summary"])}
    ours = summary[NAME]
    assert ours["filtered_position_median"] > 0 and ours["latency_p95_median"] >= ours["latency_median_median"]
    assert summary[FAILING]["failed_updates_total"] == 2  # one per run
    assert math.isnan(summary["prediction"]["filtered_position_median"])
    markdown = paths["summary_md"].read_text()
    assert "Online estimators" in markdown
    online_lines = [line for line in markdown.splitlines() if line.startswith("| 0.20 | test-dead")]
    assert len(online_lines) == 2 and f"| {ours['position_median']:.3f} |" in online_lines[0]


@pytest.mark.slow
def test_an_unknown_estimator_names_the_batch_and_online_ones():
    with pytest.raises(BenchmarkError, match=r"'gtp-slam-onlin'; available: gtp-slam, .*, gtp-slam-online"):
        BenchmarkSpec(noise=(0.2,), runs=1, estimators=("gtp-slam-onlin",)).experiments()
    with pytest.raises(BenchmarkError, match="does not take the options bogus"):
        BenchmarkSpec(noise=(0.2,), runs=1, estimators=(f"{NAME}:bogus=1",)).experiments()


@pytest.mark.slow
def test_gtpslam_estimate_replays_a_log_through_an_online_estimator(tmp_path, capsys):
    import json

    from gtpslam_env.cli import main

    log = agents.play_episode(config={"noise_std": 0.2}, seed=1)
    path = log.save(tmp_path / "episode.npz")
    assert main(["estimate", str(path), "--estimator", NAME, "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    run = estimators.run(NAME, log).online
    assert report["metrics"]["position"] == pytest.approx(rmse(run.estimate, log)["position"], rel=1e-12)
    assert report["online"]["filtered_position"] == pytest.approx(rmse(_States(run.filtered), log)["position"])
    assert report["online"]["latency_median"] > 0
