"""The seeds of a dataset split: a documented derivation, disjoint from every other seed in use.

Episode ``index`` (0, 1, …) at noise level σ of scenario ``scenario`` in split ``split`` has the seed

    seed = SPLIT_BASE[split] + int.from_bytes(sha256(key)[:8], "little")
    key  = f"gtpslam-env/dataset/v1/{split}/{scenario}/{round(σ·10⁶)}/{index}/{secret}"

``SPLIT_BASE`` is ``2⁶⁴`` for ``train`` and ``2·2⁶⁴`` for ``test``, so the two splits occupy
disjoint ranges ``[2⁶⁴, 2·2⁶⁴)`` and ``[2·2⁶⁴, 3·2⁶⁴)``, both above every seed the
benchmark draws (:func:`gtpslam_env.benchmark.experiment.experiment_seed`: 32-bit) and every
small integer the examples, tests and RL training use. Within a split the 64-bit hashes make
a repeat practically impossible; :func:`split_seeds` checks it anyway.

The Minari datasets (:mod:`gtpslam_env.datasets.nash_minari`) store seeds as 64-bit integers
(HDF5), so theirs come from :func:`minari_seed`: ``MINARI_BASE + int.from_bytes(sha256(key)[:4])``
with ``MINARI_BASE = 2⁶²`` and ``key = f"gtpslam-env/minari/v1/{name}/{index}"``, in
``[2⁶², 2⁶² + 2³²)``: above the benchmark's 32-bit seeds, below the splits' ranges.

``secret``: empty by default (anyone can re-derive the seeds, and thus regenerate the truth
with the simulator: fine for development). A leaderboard host passes a secret it keeps to
itself; the seeds are then recorded only in the truth part's manifest.
"""

from __future__ import annotations

import hashlib

SPLITS = ("train", "test")
SPLIT_BASE = {"train": 1 << 64, "test": 2 << 64}
MINARI_BASE = 1 << 62


def sigma_key(noise_std: float) -> int:
    """σ in micro-units, the integer that names a noise level in seeds and episode ids."""
    return int(round(float(noise_std) * 1_000_000))


def split_seed(split: str, scenario: str, noise_std: float, index: int, secret: str = "") -> int:
    """The seed of episode ``index`` at ``noise_std`` of ``scenario`` in ``split`` (see the module doc)."""
    if split not in SPLITS:
        raise ValueError(f"split {split!r} is unknown: expected one of {', '.join(SPLITS)}")
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ValueError(f"episode index {index!r} is invalid: expected an integer >= 0")
    key = f"gtpslam-env/dataset/v1/{split}/{scenario}/{sigma_key(noise_std)}/{index}/{secret}"
    digest = hashlib.sha256(key.encode()).digest()
    return SPLIT_BASE[split] + int.from_bytes(digest[:8], "little")


def split_seeds(split: str, scenario: str, noise_levels: list[float], episodes: int, secret: str = "") -> list[int]:
    """The seeds of ``episodes`` episodes at each of ``noise_levels``, σ-major; ``ValueError`` on a repeat."""
    seeds = [split_seed(split, scenario, s, i, secret) for s in noise_levels for i in range(episodes)]
    if len(set(seeds)) != len(seeds):  # 64-bit hashes: not expected to happen
        raise ValueError("two episodes of the split derived the same seed: choose another secret")
    return seeds


def split_of_seed(seed: int) -> str | None:
    """The split whose range holds ``seed`` (None: no dataset split's)."""
    for split, base in SPLIT_BASE.items():
        if base <= int(seed) < base + (1 << 64):
            return split
    return None


def minari_seed(name: str, index: int) -> int:
    """The seed of episode ``index`` of the Minari datasets named ``name`` (see the module doc)."""
    if isinstance(index, bool) or not isinstance(index, int) or index < 0:
        raise ValueError(f"episode index {index!r} is invalid: expected an integer >= 0")
    digest = hashlib.sha256(f"gtpslam-env/minari/v1/{name}/{index}".encode()).digest()
    return MINARI_BASE + int.from_bytes(digest[:4], "little")
