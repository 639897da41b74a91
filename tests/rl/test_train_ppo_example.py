"""``examples/train_ppo.py`` runs end to end (a tiny budget) and writes its curve and tables. Needs the ``rl`` extra."""

from __future__ import annotations

import csv

import pytest

from tests.helpers import load_example

pytest.importorskip("stable_baselines3")


def test_tiny_training_run_writes_the_curve_and_the_tables(tmp_path):
    train_ppo = load_example("train_ppo")
    out = tmp_path / "ppo"
    argv = ["--timesteps", "128", "--n-steps", "64", "--seeds", "0", "--eval-episodes", "2", "--out", str(out)]
    rows = train_ppo.main(argv)
    assert [(r["policy"], r["training_seed"]) for r in rows] == [("PPO", "0"), ("lane-keeping", "-"), ("random", "-")]
    assert all(r["episodes"] == 2 for r in rows)
    by_policy = {r["policy"]: r for r in rows}
    assert by_policy["lane-keeping"]["finish_rate"] == 1.0  # the scripted driver reaches the end of the stretch
    assert by_policy["lane-keeping"]["return_mean"] > by_policy["random"]["return_mean"]
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with open(out / "results.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert [row["policy"] for row in table] == ["PPO", "lane-keeping", "random"]
    text = (out / "results.md").read_text()
    assert "python examples/train_ppo.py --timesteps 128" in text and "| lane-keeping | - | 2 |" in text
    with open(out / "training.csv", newline="") as fh:
        training = list(csv.DictReader(fh))
    assert training and all(int(row["step"]) <= 128 for row in training)


def test_bad_arguments_are_named():
    train_ppo = load_example("train_ppo")
    with pytest.raises(SystemExit):
        train_ppo.parse_args(["--timesteps", "0"])
