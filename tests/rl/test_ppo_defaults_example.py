"""``examples/ppo_defaults.py`` runs end to end (a tiny budget): models, their speed, the table.

Needs the ``rl`` extra."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3")

SCRIPT = Path(__file__).resolve().parents[2] / "examples" / "ppo_defaults.py"


def _load():
    spec = importlib.util.spec_from_file_location("ppo_defaults", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    sys.modules["ppo_defaults"] = module
    spec.loader.exec_module(module)
    return module


@pytest.mark.slow
def test_tiny_run_trains_saves_evaluates_and_reevaluates(tmp_path, capsys):
    ppo_defaults = _load()
    out = tmp_path / "out"
    rows = ppo_defaults.main(["--timesteps", "64", "--modes", "flat", "--episodes", "1", "--out", str(out)])
    assert [r["policy"] for r in rows] == ["PPO MlpPolicy (flat)", "lane-keeping", "random"]
    assert rows[1]["finish_rate"] == 1.0 and rows[2]["finish_rate"] == 0.0
    assert (out / "ppo_flat_seed0.zip").is_file() and (out / "ppo_flat_seed0.json").is_file()
    with open(out / "results.csv", newline="") as fh:
        assert [r["policy"] for r in csv.DictReader(fh)] == [r["policy"] for r in rows]
    text = (out / "results.md").read_text()
    assert "python examples/ppo_defaults.py --timesteps 64" in text and "ppo_flat_seed0.zip" in text
    assert "| lane-keeping | - | 1 | 100% [100%, 100%]" in capsys.readouterr().out
    again = ppo_defaults.main(["--skip-training", "--modes", "flat", "--episodes", "1", "--out", str(out)])
    speed = ("episodes_per_s", "steps_per_s")
    same = [{k: v for k, v in r.items() if k not in speed} for r in (again[0], rows[0])]
    assert same[0] == same[1]  # the saved model, the same evaluation episodes
    assert "ppo_flat_seed0.zip" in (out / "results.md").read_text()  # the training's speed, from its record
