"""examples/behaviour_cloning.py on a tiny Minari dataset: it trains, drives the recovered env and reports
(the ≥ 90 % finish rate on the 1000-episode ``nash-v0`` is a measured figure, docs/datasets.md)."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

pytest.importorskip("minari")
pytest.importorskip("h5py")
pytest.importorskip("torch")

EXAMPLE = Path(__file__).parents[3] / "examples" / "behaviour_cloning.py"


@pytest.mark.slow
def test_behaviour_cloning_example_runs_and_reports(tmp_path, capsys):
    from gtpslam_env.datasets.nash_minari import make_minari_datasets

    make_minari_datasets("highway", 3, root=tmp_path / "minari", config={"horizon": 30})
    spec = importlib.util.spec_from_file_location("behaviour_cloning", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    args = [
        "--root",
        str(tmp_path / "minari"),
        "--epochs",
        "2",
        "--eval-episodes",
        "2",
        "--out",
        str(tmp_path / "r.json"),
    ]
    assert module.main(args) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["training_episodes"] == 3 and report["training_steps"] == 90 and report["eval_episodes"] == 2
    assert 0.0 <= report["finish_rate"] <= 1.0 and report["expert_finish_rate"] == 1.0
    assert report["ref_min_score"] < report["ref_max_score"] == pytest.approx(report["expert_mean_return"])
    assert "behaviour cloning: finish rate" in capsys.readouterr().out
    assert module.main(["--root", str(tmp_path / "minari"), "--dataset", "gtpslam/highway/none-v0"]) == 2
