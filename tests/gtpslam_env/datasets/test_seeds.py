"""The splits' seeds: documented, deterministic, disjoint from each other and from the benchmark's."""

from __future__ import annotations

import pytest

from gtpslam_env.benchmark.experiment import experiment_seed
from gtpslam_env.datasets.seeds import (
    MINARI_BASE,
    SPLIT_BASE,
    minari_seed,
    split_of_seed,
    split_seed,
    split_seeds,
)


def test_seeds_are_deterministic_and_in_their_split_range():
    a = split_seeds("test", "highway", [0.5, 1.0], 5)
    assert a == split_seeds("test", "highway", [0.5, 1.0], 5)
    assert len(set(a)) == 10
    assert all(split_of_seed(s) == "test" for s in a)
    assert all(split_of_seed(s) == "train" for s in split_seeds("train", "highway", [0.5, 1.0], 5))


def test_splits_benchmark_and_minari_seeds_are_disjoint():
    train = set(split_seeds("train", "highway", [0.1, 0.5], 50))
    test = set(split_seeds("test", "highway", [0.1, 0.5], 50))
    bench = {experiment_seed(b, s, r) for b in (0, 1) for s in (0.1, 0.5) for r in range(50)}
    minari = {minari_seed("highway", i) for i in range(100)}
    assert not train & test and not (train | test) & bench and not (train | test) & minari
    assert max(bench) < 2**32 <= MINARI_BASE <= min(minari) and max(minari) < 2**63  # HDF5's int64
    assert max(minari) < SPLIT_BASE["train"] <= min(train) and max(train) < SPLIT_BASE["test"] <= min(test)
    assert split_of_seed(0) is None and split_of_seed(max(minari)) is None


def test_the_derivation_is_the_documented_one():
    import hashlib

    key = "gtpslam-env/dataset/v1/test/merge/500000/3/"
    expected = SPLIT_BASE["test"] + int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
    assert split_seed("test", "merge", 0.5, 3) == expected


def test_a_secret_changes_every_seed():
    plain = split_seeds("test", "highway", [0.5], 20)
    secret = split_seeds("test", "highway", [0.5], 20, secret="held back")
    assert not set(plain) & set(secret)


@pytest.mark.parametrize(("split", "index"), [("valid", 0), ("test", -1), ("test", 1.5)])
def test_bad_split_or_index(split, index):
    with pytest.raises(ValueError, match="split|index"):
        split_seed(split, "highway", 0.5, index)
