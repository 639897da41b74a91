"""Export an estimate and its episode's ground truth for external evaluation tools (``evo``).

``gtpslam export LOG --estimator NAME --format tum --out DIR`` runs the estimator on the
log's problem and writes, for each vehicle ``i``:

- ``DIR/vehicle_<i>.truth.tum`` and ``DIR/vehicle_<i>.estimate.tum``: TUM trajectory
  files, one line ``t x y z qx qy qz qw`` per step the vehicle drove, ``k = 0 …`` its
  finish step (``log.finish_steps``), with ``t = k·dt``, ``z = 0``, ``qx = qy = 0``,
  ``qz = sin(θ/2)``, ``qw = cos(θ/2)`` (a rotation by the heading θ about the vertical);

and ``DIR/landmarks.csv``: ``id, kind, truth_x, truth_y, estimate_x, estimate_y`` for the
problem's landmarks (those the observer measured, :attr:`~gtpslam_env.log.Problem.landmark_ids`).

Every number is written at full precision (Python's shortest round-trip repr), and every
file atomically (:mod:`gtpslam_env.atomic`). The files of an earlier export of a log with
more vehicles are left as they were: export to an empty folder.

The trajectories hold ``x_0``, which :func:`gtpslam_env.metrics.rmse` does not score: evo's
APE on them without alignment is the project's position error at each step, and over
``k ≥ 1`` its RMSE is :func:`~gtpslam_env.metrics.rmse`'s. evo's RPE with ``--delta 1``
(or any delta with ``--all_pairs``) is :func:`~gtpslam_env.metrics.rpe`'s.
Example, with evo installed (``pip install evo``)::

    gtpslam episode --seed 0 --save ep.npz
    gtpslam export ep.npz --estimator gtp-slam --format tum --out ep-tum
    evo_ape tum ep-tum/vehicle_0.truth.tum ep-tum/vehicle_0.estimate.tum
    evo_rpe tum ep-tum/vehicle_0.truth.tum ep-tum/vehicle_0.estimate.tum --delta 1 --delta_unit f
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.log import EpisodeLog
from gtpslam_env.metrics import HasTrajectories, estimate_states

FORMATS = ("tum",)
LANDMARK_COLUMNS = ("id", "kind", "truth_x", "truth_y", "estimate_x", "estimate_y")


class ExportError(ValueError):
    """A bad export request (an unknown format, an estimate that does not fit the log)."""


@dataclass(frozen=True)
class TumExport:
    """The files :func:`export_tum` wrote: per vehicle, in vehicle order, and the landmarks."""

    truth: tuple[Path, ...]
    estimate: tuple[Path, ...]
    landmarks: Path


def tum_trajectory(states: np.ndarray, dt: float) -> str:
    """The TUM trajectory text of states ``(n, 3)`` at steps ``k = 0 … n−1``: ``t x y z qx qy qz qw`` lines,
    ``t = k·dt``, ``z = qx = qy = 0``, ``qz = sin(θ/2)``, ``qw = cos(θ/2)``."""
    states = np.asarray(states, dtype=float)
    half = states[:, 2] / 2.0
    lines = ["# t x y z qx qy qz qw"]
    for k, (x, y, _), qz, qw in zip(range(len(states)), states, np.sin(half), np.cos(half), strict=True):
        lines.append(" ".join((_num(round(k * dt, 9)), _num(x), _num(y), "0", "0", "0", _num(qz), _num(qw))))
    return "\n".join(lines) + "\n"


def export_tum(
    estimate: HasTrajectories, log: EpisodeLog, out: str | os.PathLike, observer: int | None = None
) -> TumExport:
    """Write ``estimate`` (of ``log.problem(observer)``) and ``log``'s ground truth into the folder ``out``
    (created if missing) as TUM trajectories and ``landmarks.csv`` (see the module doc).

    ``estimate.states`` must be ``(N, K+1, 3)`` like ``log.states``; ``estimate.landmarks``
    ``(M, 2)`` in the order of the problem's ``landmark_ids`` (or None: the estimate columns
    are then ``nan``). Raises :class:`ExportError` if either does not fit.
    """
    try:
        states = estimate_states(estimate, log)
    except ValueError as exc:
        raise ExportError(str(exc)) from exc
    ids = log.measured_landmarks(observer)
    est_lm = np.full((ids.size, 2), np.nan)
    if estimate.landmarks is not None:
        est_lm = np.asarray(estimate.landmarks, dtype=float)
        if est_lm.shape != (ids.size, 2):
            raise ExportError(
                f"estimate.landmarks has shape {est_lm.shape}, expected {(ids.size, 2)}: the landmarks of "
                f"log.problem(observer={observer}), which holds the {ids.size} landmarks its observer measured"
            )
    out = Path(out)
    truth, est = [], []
    for i, finish in enumerate(np.asarray(log.finish_steps).tolist()):
        for paths, source, what in ((truth, log.states, "truth"), (est, states, "estimate")):
            path = out / f"vehicle_{i}.{what}.tum"
            paths.append(atomic_write_text(path, tum_trajectory(source[i, : finish + 1], log.dt)))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(LANDMARK_COLUMNS)
    for j, lm_id in enumerate(ids.tolist()):
        t, e = log.landmarks[lm_id], est_lm[j]
        writer.writerow([lm_id, str(log.landmark_kinds[lm_id]), _num(t[0]), _num(t[1]), _num(e[0]), _num(e[1])])
    landmarks = atomic_write_text(out / "landmarks.csv", buf.getvalue())
    return TumExport(truth=tuple(truth), estimate=tuple(est), landmarks=landmarks)


def export(
    estimate: HasTrajectories,
    log: EpisodeLog,
    out: str | os.PathLike,
    format: str = "tum",
    observer: int | None = None,
) -> TumExport:
    """Write ``estimate`` and ``log``'s ground truth into ``out`` in ``format`` (one of :data:`FORMATS`)."""
    if format not in FORMATS:
        raise ExportError(f"unknown export format {format!r}: expected one of {', '.join(FORMATS)}")
    return export_tum(estimate, log, out, observer=observer)


def _num(value: float) -> str:
    return repr(float(value))
