"""``examples/tasks/run_tasks.py``: a tiny PPO run on a task's batched env, its model evaluated
through ``gtpslam_env.evaluation`` beside the baselines, and the tables.

Needs torch."""

from __future__ import annotations

import csv

import pytest

from tests.helpers import load_example

pytest.importorskip("torch")


def test_train_evaluate_and_table_on_a_tiny_budget(tmp_path, monkeypatch):
    run_tasks = load_example("tasks/run_tasks")
    vec = run_tasks._vec_module()
    real_parse = vec.parse_args
    tiny = ["--num-envs", "4", "--num-steps", "32", "--minibatches", "2", "--update-epochs", "1"]
    monkeypatch.setattr(vec, "parse_args", lambda argv: real_parse([*argv, *tiny]))
    monkeypatch.setattr(run_tasks, "_vec_module", lambda: vec)
    run_tasks.main(["train-vec", "--tasks", "merge-in", "--seeds", "3", "--timesteps", "128", "--out", str(tmp_path)])
    model = tmp_path / "models" / "merge-in-seed3.pt"
    assert model.is_file()
    run_tasks.main(["evaluate", "--tasks", "merge-in", "--policies", "lane-keeping", "ppo", "--episodes", "2",
                    "--out", str(tmp_path)])  # fmt: skip
    with open(tmp_path / "results.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["task"], r["policy"]) for r in rows] == [
        ("merge-in", "lane-keeping"),
        ("merge-in", "ppo-vec-merge-in-seed3"),
    ]
    assert rows[0]["finish_rate"] == "0.0" and rows[0]["collision_rate"] == "1.0"  # lane keeping hits the car beside
    assert float(rows[1]["episodes"]) == 2
    text = (tmp_path / "results.md").read_text()
    assert "| merge-in | lane-keeping | 2 | 0% [0%, 0%] | 100% [100%, 100%]" in text
    summary = (tmp_path / "evaluations" / "merge-in" / "lane-keeping" / "summary.md").read_text()
    assert "python examples/tasks/run_tasks.py evaluate --tasks merge-in --policies lane-keeping ppo" in summary
