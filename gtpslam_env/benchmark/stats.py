"""The benchmark's statistics: bootstrap intervals (of the median, of the gap closed) and a paired sign test.

All are plain functions of arrays, deterministic for a given seed, and independent of
the rest of the benchmark so that they can be checked on cases with known answers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BOOTSTRAP_RESAMPLES = 4000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def bootstrap_median_ci(
    values: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """The percentile-bootstrap ``confidence`` interval of the median of ``values``.

    ``resamples`` resamples with replacement, drawn from a generator seeded with ``seed``:
    the same values give the same interval. Non-finite values are dropped; with none left
    the interval is ``(nan, nan)``, with one it is that value twice.
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} is invalid: expected a number in (0, 1)")
    if isinstance(resamples, bool) or not isinstance(resamples, int) or resamples < 1:
        raise ValueError(f"resamples = {resamples!r} is invalid: expected an integer >= 1")
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if x.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    medians = np.median(x[rng.integers(0, x.size, size=(resamples, x.size))], axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(medians, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_gap_closed_ci(
    baseline: np.ndarray,
    oracle: np.ndarray,
    estimator: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """The paired percentile-bootstrap interval of the gap closed,
    ``(median(baseline) − median(estimator)) / (median(baseline) − median(oracle))``.

    The three arrays hold one value per episode (the same episodes, in the same order);
    episodes where any is non-finite are dropped, and each resample draws whole episodes.
    Returns ``(low, high, share)``: the interval over the resamples with a positive gap
    (the oracle better), and the share of resamples that have one; ``(nan, nan, share)``
    when fewer than half do (the gap itself is not resolved).
    """
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence = {confidence!r} is invalid: expected a number in (0, 1)")
    b, o, e = (np.asarray(v, dtype=float).ravel() for v in (baseline, oracle, estimator))
    if not b.shape == o.shape == e.shape:
        raise ValueError(f"the arrays have {b.size}, {o.size} and {e.size} entries: expected one per episode in each")
    ok = np.isfinite(b) & np.isfinite(o) & np.isfinite(e)
    b, o, e = b[ok], o[ok], e[ok]
    if b.size == 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, b.size, size=(resamples, b.size))
    mb, mo, me = (np.median(v[idx], axis=1) for v in (b, o, e))
    gap = mb - mo
    positive = gap > 0
    share = float(np.mean(positive))
    if share < 0.5:
        return float("nan"), float("nan"), share
    closed = (mb[positive] - me[positive]) / gap[positive]
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(closed, [alpha, 1.0 - alpha])
    return float(lo), float(hi), share


def sign_test(wins: int, losses: int) -> float:
    """Two-sided exact sign-test p-value of ``wins`` against ``losses`` (ties left out).

    Under the null hypothesis each untied pair is a win with probability 1/2, so
    ``p = min(1, 2 · P(Binomial(n, 1/2) <= min(wins, losses)))`` with ``n = wins + losses``;
    all ``n`` pairs won gives ``2 · 0.5**n``. NaN when there is no untied pair.
    """
    for name, v in (("wins", wins), ("losses", losses)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"{name} = {v!r} is invalid: expected an integer >= 0")
    n = int(wins) + int(losses)
    if n == 0:
        return float("nan")
    k = min(int(wins), int(losses))
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


@dataclass(frozen=True)
class Paired:
    """A paired comparison of an estimator against a reference on the same episodes."""

    pairs: int  # episodes where both have a finite value
    wins: int  # episodes where the estimator's value is strictly lower (better)
    losses: int  # episodes where it is strictly higher
    p_value: float  # two-sided sign test of wins against losses

    @property
    def better_fraction(self) -> float:
        """The fraction of the paired episodes in which the estimator is better (ties count as not)."""
        return self.wins / self.pairs if self.pairs else float("nan")


def paired_comparison(values: np.ndarray, reference: np.ndarray) -> Paired:
    """Compare ``values[i]`` with ``reference[i]`` (lower is better) over the pairs where both are finite."""
    a = np.asarray(values, dtype=float).ravel()
    b = np.asarray(reference, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired values have {a.size} and {b.size} entries: expected one per episode in both")
    both = np.isfinite(a) & np.isfinite(b)
    wins, losses = int(np.sum(a[both] < b[both])), int(np.sum(a[both] > b[both]))
    return Paired(pairs=int(both.sum()), wins=wins, losses=losses, p_value=sign_test(wins, losses))
