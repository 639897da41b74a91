"""The benchmark's statistics: bootstrap intervals (of the median or mean, of the gap closed), a paired
sign test, the paired median difference, and the summary of the rows per (σ, estimator) built on them
(:func:`summarise`).

The interval and test functions are plain functions of arrays, deterministic for a given
seed, so that they can be checked on cases with known answers.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from gtpslam_env.benchmark.experiment import START_PREFIX

BOOTSTRAP_RESAMPLES = 4000
BOOTSTRAP_SEED = 0
CONFIDENCE = 0.95


def bootstrap_ci(
    values: np.ndarray,
    statistic: Callable[..., np.ndarray] = np.median,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """The percentile-bootstrap ``confidence`` interval of ``statistic`` (``np.median``,
    ``np.mean``: a reduction taking ``axis=``) of ``values``.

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
    stats = statistic(x[rng.integers(0, x.size, size=(resamples, x.size))], axis=1)
    alpha = (1.0 - confidence) / 2.0
    lo, hi = np.quantile(stats, [alpha, 1.0 - alpha])
    return float(lo), float(hi)


def bootstrap_median_ci(
    values: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """The percentile-bootstrap ``confidence`` interval of the median of ``values``
    (:func:`bootstrap_ci` with ``np.median``)."""
    return bootstrap_ci(values, np.median, confidence=confidence, resamples=resamples, seed=seed)


def bootstrap_mean_ci(
    values: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float]:
    """The percentile-bootstrap ``confidence`` interval of the mean of ``values`` (a rate, for
    0/1 values; :func:`bootstrap_ci` with ``np.mean``)."""
    return bootstrap_ci(values, np.mean, confidence=confidence, resamples=resamples, seed=seed)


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


def paired_median_difference(
    values: np.ndarray,
    reference: np.ndarray,
    *,
    confidence: float = CONFIDENCE,
    resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = BOOTSTRAP_SEED,
) -> tuple[float, float, float]:
    """The median of the per-episode differences ``values[i] − reference[i]`` (negative: the
    estimator lower) and its percentile-bootstrap interval, each resample drawing whole episodes.

    Unlike the difference of two medians, it keeps the pairing: two estimators on the same episodes
    whose values swap around a flat middle of the distribution can have medians apart while the
    typical episode's difference is near zero. Returns ``(median, low, high)`` over the pairs where
    both are finite; ``(nan, nan, nan)`` without one.
    """
    a = np.asarray(values, dtype=float).ravel()
    b = np.asarray(reference, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"paired values have {a.size} and {b.size} entries: expected one per episode in both")
    both = np.isfinite(a) & np.isfinite(b)
    d = a[both] - b[both]
    lo, hi = bootstrap_ci(d, np.median, confidence=confidence, resamples=resamples, seed=seed)
    return (float(np.median(d)) if d.size else float("nan")), lo, hi


# --- the summary of the rows ------------------------------------------------------------

SUMMARY_METRICS = ("position", "landmark", "ego_position", "heading", "rpe_position", "rpe_heading", "wall_time")
CI_METRICS = ("position", "landmark", "ego_position", "heading", "rpe_position")  # median with a bootstrap interval
# online estimators (experiment.ONLINE_COLUMNS; NaN for batch ones): median and quartiles over the runs
ONLINE_SUMMARY_METRICS = (
    "filtered_position",
    "filtered_ego_position",
    "filtered_heading",
    "latency_median",
    "latency_p95",
)
PAIRED_METRICS = ("position", "landmark")  # paired against the reference, the guard and the ablation
REFERENCE = "bundle-adjustment"  # what every estimator is compared with, episode by episode
GUARD = "prediction"  # the degeneracy guard: the drivers' game with no measurements, where present
ABLATION = "motion-priors"  # the game-prior ablation: gtp-slam without its interaction terms, where present
PAIRED_ROLES = ("reference", "guard", "ablation")
# objective recovery (experiment.RECOVERY_COLUMNS): medians, and the lane-offset RMSE pooled over every driver
RECOVERY_SUMMARY = (
    "lane_offset_rmse_pooled",
    "lane_offset_prior_rmse_pooled",
    "weight_cosine_median",
    "weight_cosine_prior_median",
)
OBJECTIVES_BASELINE = "gtp-slam"  # told the nominal objectives
OBJECTIVES_ORACLE = "oracle-objectives"  # told the true objectives
# consistency (metrics.anees over the runs with a finite NEES; NaN without covariances): the ANEES
# (1 if consistent), its two-sided 95 % χ² bounds for that run count, and the count
NEES_METRICS = ("position", "landmark")
CONSISTENCY_COLUMNS = tuple(f"anees_{m}{q}" for m in NEES_METRICS for q in ("", "_low", "_high", "_runs"))
SUMMARY_COLUMNS = (
    "noise_std",
    "estimator",
    "runs",
    "failed",
    "not_converged",
    *(f"{m}_{q}" for m in SUMMARY_METRICS for q in ("median", "q25", "q75")),
    *(f"{m}_{q}" for m in ONLINE_SUMMARY_METRICS for q in ("median", "q25", "q75")),
    "failed_updates_total",
    *(f"{m}_ci_{end}" for m in CI_METRICS for end in ("low", "high")),
    "reference",
    *(f"{m}_vs_reference_{q}" for m in PAIRED_METRICS for q in ("pairs", "better", "p")),
    "guard",
    *(f"{m}_vs_guard_{q}" for m in PAIRED_METRICS for q in ("pairs", "better", "p")),
    "ablation",
    *(f"{m}_vs_ablation_{q}" for m in PAIRED_METRICS for q in ("pairs", "better", "p")),
    "scored_steps_median",
    "rpe_delta",
    *RECOVERY_SUMMARY,
    *CONSISTENCY_COLUMNS,
)


def start_columns_of(rows: list[dict[str, Any]], suffix: str = "") -> tuple[str, ...]:
    """The ``start_dx_<j><suffix>`` columns found in ``rows``, in vehicle order."""
    found = {}
    for row in rows:
        for k in row:
            j = k[len(START_PREFIX) : len(k) - len(suffix)]
            if k.startswith(START_PREFIX) and k.endswith(suffix) and j.isdigit():
                found[k] = int(j)
    return tuple(sorted(found, key=found.__getitem__))


def row_value(row: dict[str, Any] | None, column: str) -> float:
    """``row[column]`` as a float; NaN for a missing row, a failed one, or a cell that is no number."""
    if row is None or row.get("status") == "failed":
        return float("nan")
    try:
        return float(row.get(column, float("nan")))
    except (TypeError, ValueError):
        return float("nan")


def summarise(
    rows: list[dict[str, Any]], *, reference: str = REFERENCE, guard: str = GUARD, ablation: str = ABLATION
) -> list[dict[str, Any]]:
    """Per (σ, estimator), over the runs that did not fail: median and quartiles of every
    metric, the median's bootstrap 95 % interval (seeded: the same rows give the same
    interval), the paired comparison against ``reference``, ``guard`` and ``ablation`` on the
    same runs (fraction of runs with a lower RMSE, two-sided sign-test p-value; NaN for
    the estimator itself or where it did not run), the median scored steps, the step offset
    ``rpe_delta`` of the relative pose error columns ``rpe_*`` (NaN in rows without them) and
    the mean signed start error ``start_dx_<j>_mean`` of each non-ego vehicle ``j`` [m]."""
    groups: dict[tuple[float, str], list[dict[str, Any]]] = defaultdict(list)
    order: list[tuple[float, str]] = []
    for row in rows:
        key = (float(row["noise_std"]), str(row["estimator"]))
        if key not in groups:
            order.append(key)
        groups[key].append(row)
    starts = start_columns_of(rows)
    by_run = {key: {int(r["run"]): r for r in group} for key, group in groups.items()}
    out = []
    for key in sorted(order, key=lambda k: (k[0], order.index(k))):
        group = groups[key]
        ok = [r for r in group if r["status"] != "failed"]
        entry: dict[str, Any] = {
            "noise_std": key[0],
            "estimator": key[1],
            "runs": len(group),
            "failed": len(group) - len(ok),
            "not_converged": sum(r["status"] == "not-converged" for r in group),
        }
        for m in (*SUMMARY_METRICS, *ONLINE_SUMMARY_METRICS):
            values = np.array([row_value(r, m) for r in ok], dtype=float)
            values = values[np.isfinite(values)]
            q = np.percentile(values, [50, 25, 75]) if values.size else [float("nan")] * 3
            entry.update({f"{m}_median": float(q[0]), f"{m}_q25": float(q[1]), f"{m}_q75": float(q[2])})
            if m in CI_METRICS:
                entry[f"{m}_ci_low"], entry[f"{m}_ci_high"] = bootstrap_median_ci(values)
        for role, other in zip(PAIRED_ROLES, (reference, guard, ablation), strict=True):
            theirs = by_run.get((key[0], other))
            entry[role] = other if theirs is not None else ""
            for m in PAIRED_METRICS:
                cells = dict.fromkeys(("pairs", "better", "p"), float("nan"))
                if theirs is not None and other != key[1]:
                    runs = sorted(by_run[key])
                    mine = [row_value(by_run[key][r], m) for r in runs]
                    paired = paired_comparison(np.array(mine), np.array([row_value(theirs.get(r), m) for r in runs]))
                    cells = {"pairs": paired.pairs, "better": paired.better_fraction, "p": paired.p_value}
                entry.update({f"{m}_vs_{role}_{q}": v for q, v in cells.items()})
        updates = np.array([row_value(r, "failed_updates") for r in ok], dtype=float)
        updates = updates[np.isfinite(updates)]
        entry["failed_updates_total"] = float(updates.sum()) if updates.size else float("nan")
        steps = np.array([row_value(r, "scored_steps") for r in ok], dtype=float)
        entry["scored_steps_median"] = (
            float(np.median(steps[np.isfinite(steps)])) if np.isfinite(steps).any() else float("nan")
        )
        deltas = np.array([row_value(r, "rpe_delta") for r in ok], dtype=float)
        entry["rpe_delta"] = float(deltas[np.isfinite(deltas)][0]) if np.isfinite(deltas).any() else float("nan")
        entry.update(_recovery_summary(ok))
        for c in starts:
            dx = np.array([row_value(r, c) for r in ok], dtype=float)
            entry[f"{c}_mean"] = float(dx[np.isfinite(dx)].mean()) if np.isfinite(dx).any() else float("nan")
        entry.update(consistency_cells(ok))
        out.append(entry)
    return out


def consistency_cells(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The :data:`CONSISTENCY_COLUMNS` of one (σ, estimator) group: ``metrics.anees`` of its
    rows' ``nees_position``/``nees_landmark`` (2-dof) over the runs where they are finite."""
    from gtpslam_env.metrics import POSITION_DOF, anees

    out: dict[str, Any] = {}
    for m in NEES_METRICS:
        a = anees([row_value(r, f"nees_{m}") for r in rows], POSITION_DOF)
        out.update({f"anees_{m}": a.value, f"anees_{m}_low": a.low, f"anees_{m}_high": a.high})
        out[f"anees_{m}_runs"] = a.runs
    return out


def _recovery_summary(ok: list[dict[str, Any]]) -> dict[str, float]:
    """:data:`RECOVERY_SUMMARY` over the rows ``ok`` (every episode has the same number of non-ego
    drivers, so the RMS of the per-episode RMSEs is the RMSE pooled over every driver)."""
    out = {}
    for column in ("lane_offset_rmse", "lane_offset_prior_rmse"):
        v = np.array([row_value(r, column) for r in ok], dtype=float)
        v = v[np.isfinite(v)]
        out[f"{column}_pooled"] = float(np.sqrt(np.mean(v**2))) if v.size else float("nan")
    for column in ("weight_cosine", "weight_cosine_prior"):
        v = np.array([row_value(r, column) for r in ok], dtype=float)
        v = v[np.isfinite(v)]
        # a distance ≥ 0: rows written before experiment.weight_cosine_distance clipped may hold -1e-17
        out[f"{column}_median"] = max(0.0, float(np.median(v))) if v.size else float("nan")
    return out


def has_consistency(summary: list[dict[str, Any]]) -> bool:
    """Whether any (σ, estimator) of ``summary`` has an ANEES (some estimator gave covariances)."""
    return any(math.isfinite(float(r.get(f"anees_{m}", float("nan")))) for r in summary for m in NEES_METRICS)
