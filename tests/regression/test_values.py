"""The regression tier's data file and its check: every entry says what it is, and
``check_measured`` passes what keeps to the measured value and names the key when it does not."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.helpers import REMEASURE, VALUES, check_measured

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def comparing(monkeypatch):
    """These tests check the comparison itself: never in a re-measure run's recording mode."""
    monkeypatch.delenv(REMEASURE, raising=False)


def test_every_entry_has_a_value_the_test_that_measures_it_and_how():
    values = json.loads(VALUES.read_text())
    assert list(values) == sorted(values)  # remeasure.py --write keeps them sorted
    for key, entry in values.items():
        assert entry.get("value") is not None, key
        assert isinstance(entry.get("how"), str) and entry["how"], key
        path, _, name = entry["test"].partition("::")
        assert (ROOT / path).is_file(), (key, path)
        function = name.split("[")[0]
        assert f"def {function}(" in (ROOT / path).read_text(), (key, entry["test"])


def test_check_measured_keeps_to_the_measured_value_by_kind():
    key = "sweep.sparse_preset.unseen_steps"  # [0, 167, 167]
    was = json.loads(VALUES.read_text())[key]["value"]
    assert check_measured(key, was, kind="equal") == was
    assert check_measured(key, [0, 200, 200]) == was  # "at most" 1.25 × 167 = 208.75
    with pytest.raises(AssertionError, match=rf"{key}: computed .* \(at most, margin 1.25×\).*remeasure.py {key}"):
        check_measured(key, [0, 210, 167])
    check_measured(key, [0, 140, 140], kind="at least")  # 167 / 1.25 = 133.6
    with pytest.raises(AssertionError, match="at least"):
        check_measured(key, [0, 130, 167], kind="at least")
    check_measured(key, [0, 170, 165], margin=1.02, kind="within")  # ±3.34 steps
    with pytest.raises(AssertionError, match="within"):
        check_measured(key, [1, 167, 167], margin=1.02, kind="within")  # nothing moves from 0
    with pytest.raises(AssertionError, match="equal"):
        check_measured(key, [0, 167, 166], kind="equal")


def test_check_measured_refuses_bad_arguments():
    key = "sweep.sparse_preset.unseen_steps"
    with pytest.raises(AssertionError, match=r"computed shape \(2,\), measured \(3,\)"):
        check_measured(key, [0, 167])
    with pytest.raises(ValueError, match="kind = 'exact' is invalid: expected one of at most, at least, within, equal"):
        check_measured(key, [0, 167, 167], kind="exact")
    with pytest.raises(ValueError, match="margin = 0.9 is invalid"):
        check_measured(key, [0, 167, 167], margin=0.9)
    with pytest.raises(KeyError, match="no.such.key"):
        check_measured("no.such.key", 1.0)
