"""`gtpslam estimate`: any registered estimator on a saved log, through estimators.run."""

from __future__ import annotations

import json

import pytest

import agents
from gtpslam_env import cli
from gtpslam_env.cli.estimate import TRUTH_LINE

CONFIG = {"noise_std": 0.2, "horizon": 12, "driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    return agents.play_episode(config=CONFIG, seed=4).save(tmp_path_factory.mktemp("log") / "ep.npz")


def test_the_oracle_runs_and_its_output_says_it_read_the_truth(saved, capsys):
    assert cli.main(["estimate", str(saved), "--estimator", "oracle-objectives"]) == 0
    out = capsys.readouterr().out
    assert TRUTH_LINE in out and "vehicle position RMSE" in out
    assert cli.main(["estimate", str(saved), "--estimator", "oracle-objectives", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["reads_truth"] is True and report["diagnostics"]["reads_truth"] is True


def test_an_ordinary_estimator_does_not_say_so(saved, capsys):
    assert cli.main(["estimate", str(saved), "--estimator", "prediction"]) == 0
    assert "READS THE TRUTH" not in capsys.readouterr().out
    assert cli.main(["estimate", str(saved), "--estimator", "prediction", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["reads_truth"] is False


def test_an_online_estimator_adds_its_filtered_rmse(saved, capsys):
    assert cli.main(["estimate", str(saved), "--estimator", "bundle-adjustment-online"]) == 0
    assert "online: filtered vehicle RMSE" in capsys.readouterr().out


def test_errors_exit_2_with_the_reason(saved, tmp_path, capsys):
    assert cli.main(["estimate", str(saved), "--estimator", "nope"]) == 2
    assert "unknown estimator 'nope'" in capsys.readouterr().err
    assert cli.main(["estimate", str(tmp_path / "missing.npz")]) == 2
    assert "no such file" in capsys.readouterr().err
