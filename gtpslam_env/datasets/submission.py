"""Submissions: an estimator's answers to a dataset's problems, as the files ``gtpslam export`` writes.

A submission is a folder with one sub-folder per episode, named by the episode's id
(``sigma0.5000_ep0000``, the dataset manifest's ids), each holding

- ``vehicle_<i>.estimate.tum`` for every vehicle ``i``: a TUM trajectory
  (:func:`gtpslam_env.export.tum_trajectory`: ``t x y z qx qy qz qw`` lines, ``#`` comments),
  one pose per step ``k = 0, 1, …`` with ``t = k·dt``, either for every step of the problem
  (``K + 1`` poses, what :func:`write_submission` writes) or up to the vehicle's finish step
  (what ``gtpslam export`` writes from a log); the heading is ``θ = 2·atan2(qz, qw)``;
- ``landmarks.csv``: ``gtpslam export``'s columns (``id, kind, truth_x, truth_y, estimate_x,
  estimate_y``; the truth columns may be empty) with one row per landmark of the problem
  (its ``landmark_ids``), in any order;
- optionally, covariances for the ANEES: ``vehicle_<i>.covariance.txt`` for every vehicle,
  one line ``t cxx cxy cyy`` (the world-frame position covariance) per pose of its TUM file,
  and the ``landmarks.csv`` columns ``cov_xx, cov_xy, cov_yy``. ``nan`` marks a pose or
  landmark without a covariance (skipped by :func:`gtpslam_env.metrics.nees`).

Other files (``gtpslam export``'s ``vehicle_<i>.truth.tum``) are ignored. :func:`read_submission`
checks everything and raises :class:`SubmissionError` naming the file and the line of the
first problem: a missing file, a wrong number of poses, a timestamp off its step, a
malformed or non-finite number, a missing, unknown or repeated landmark id.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.export import LANDMARK_COLUMNS, tum_trajectory
from gtpslam_env.problem import Problem

COVARIANCE_COLUMNS = ("cov_xx", "cov_xy", "cov_yy")
TIME_TOLERANCE = 1e-6  # [s] a TUM timestamp's distance from its step's k·dt
QUATERNION_TOLERANCE = 1e-3  # |‖q‖ − 1| accepted


class SubmissionError(ValueError):
    """A submission that cannot be scored; the message names the file and line."""


@dataclass(frozen=True)
class Expected:
    """What an episode's answer must fit: ``n_vehicles``, ``horizon`` ``K``, ``dt``, the
    ``landmark_ids`` and, when scoring against a log, each vehicle's finish step (a TUM file
    may stop there)."""

    n_vehicles: int
    horizon: int
    dt: float
    landmark_ids: np.ndarray
    finish_steps: np.ndarray | None = None


@dataclass(frozen=True)
class SubmittedEstimate:
    """One episode's answer, read back: ``states`` ``(N, K+1, 3)`` (poses after a file's last one
    repeat it: those steps are not scored), ``landmarks`` ``(M, 2)`` in ``landmark_ids`` order,
    ``covariances`` (``states`` ``(N, K+1, 3, 3)`` with the position block, ``landmarks``
    ``(M, 2, 2)``) or None when none were submitted."""

    states: np.ndarray
    landmarks: np.ndarray
    covariances: object | None = None


@dataclass(frozen=True)
class _Covariances:
    states: np.ndarray
    landmarks: np.ndarray


def write_submission(estimate, problem: Problem, out: str | os.PathLike) -> Path:
    """Write ``estimate`` (an :class:`~estimators.base.Estimate` of ``problem``) into the episode folder
    ``out``: every vehicle's ``K + 1`` poses, ``landmarks.csv`` (truth columns empty) and, if the
    estimate carries covariances, the covariance files. Returns ``out``."""
    out = Path(out)
    states = np.asarray(estimate.states, dtype=float)
    n, k1 = problem.n_players, problem.horizon + 1
    if states.shape != (n, k1, 3):
        raise ValueError(f"estimate.states has shape {states.shape}, expected {(n, k1, 3)} (the problem's)")
    dt = float(problem.game.dt)
    cov = getattr(estimate, "covariances", None)
    for i in range(n):
        atomic_write_text(out / f"vehicle_{i}.estimate.tum", tum_trajectory(states[i], dt))
        if cov is not None:
            p = np.asarray(cov.states, dtype=float)[i]
            lines = ["# t cxx cxy cyy"]
            lines += [" ".join(_num(v) for v in (round(k * dt, 9), c[0, 0], c[0, 1], c[1, 1])) for k, c in enumerate(p)]
            atomic_write_text(out / f"vehicle_{i}.covariance.txt", "\n".join(lines) + "\n")
    landmarks = np.asarray(estimate.landmarks, dtype=float).reshape(-1, 2)
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(LANDMARK_COLUMNS + (COVARIANCE_COLUMNS if cov is not None else ()))
    for j, lm_id in enumerate(np.asarray(problem.landmark_ids).tolist()):
        row = [lm_id, str(problem.landmark_kinds[j]), "", "", _num(landmarks[j, 0]), _num(landmarks[j, 1])]
        if cov is not None:
            c = np.asarray(cov.landmarks, dtype=float)[j]
            row += [_num(c[0, 0]), _num(c[0, 1]), _num(c[1, 1])]
        writer.writerow(row)
    atomic_write_text(out / "landmarks.csv", buf.getvalue())
    return out


def read_submission(folder: str | os.PathLike, expected: Expected) -> SubmittedEstimate:
    """The answer in the episode folder ``folder``, checked against ``expected`` (see the module doc);
    :class:`SubmissionError` names the file and line of the first problem."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SubmissionError(f"{folder}: the episode's folder is missing")
    n, k1 = expected.n_vehicles, expected.horizon + 1
    states = np.zeros((n, k1, 3))
    counts = []
    for i in range(n):
        rows = _table(folder / f"vehicle_{i}.estimate.tum", 8, expected, i)
        counts.append(len(rows))
        for k, (line, values) in enumerate(rows):
            qx, qy, qz, qw = values[4:8]
            norm = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
            if abs(norm - 1.0) > QUATERNION_TOLERANCE:
                path = folder / f"vehicle_{i}.estimate.tum"
                raise SubmissionError(f"{path}:{line}: quaternion norm {norm:.6g}, expected 1")
            states[i, k] = (values[1], values[2], 2.0 * math.atan2(qz, qw))
        states[i, len(rows) :] = states[i, len(rows) - 1]
    cov_files = [folder / f"vehicle_{i}.covariance.txt" for i in range(n)]
    given = [p.is_file() for p in cov_files]
    cov_states = None
    if any(given):
        if not all(given):
            missing = cov_files[given.index(False)]
            raise SubmissionError(f"{missing} is missing: give every vehicle's covariance file, or none")
        cov_states = np.full((n, k1, 3, 3), np.nan)
        for i, path in enumerate(cov_files):
            rows = _table(path, 4, expected, i, allow_nan=True, count=counts[i])
            for k, (_, (_, cxx, cxy, cyy)) in enumerate(rows):
                cov_states[i, k, :2, :2] = ((cxx, cxy), (cxy, cyy))
    landmarks, cov_landmarks = _landmarks(folder / "landmarks.csv", expected.landmark_ids)
    covariances = None
    if cov_states is not None or cov_landmarks is not None:
        m = len(expected.landmark_ids)
        covariances = _Covariances(
            states=cov_states if cov_states is not None else np.full((n, k1, 3, 3), np.nan),
            landmarks=cov_landmarks if cov_landmarks is not None else np.full((m, 2, 2), np.nan),
        )
    return SubmittedEstimate(states=states, landmarks=landmarks, covariances=covariances)


def _table(
    path: Path, columns: int, expected: Expected, vehicle: int, *, allow_nan: bool = False, count: int | None = None
) -> list[tuple[int, tuple[float, ...]]]:
    """The ``(line number, values)`` of a whitespace-separated text file with a timestamp first, checked."""
    if not path.is_file():
        raise SubmissionError(f"{path} is missing: vehicle_{vehicle}'s answer")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SubmissionError(f"{path}: cannot read it: {exc}") from exc
    rows = []
    for line, raw in enumerate(text.splitlines(), start=1):
        stripped = raw.strip()
        if not stripped or stripped.startswith("#"):
            continue
        parts = stripped.split()
        if len(parts) != columns:
            raise SubmissionError(f"{path}:{line}: {len(parts)} values, expected {columns}")
        try:
            values = tuple(float(p) for p in parts)
        except ValueError:
            bad = next(p for p in parts if not _is_float(p))
            raise SubmissionError(f"{path}:{line}: {bad!r} is not a number") from None
        finite = [math.isfinite(v) for v in values]
        if not all(finite[:1]) or not (allow_nan or all(finite)) or any(math.isinf(v) for v in values):
            raise SubmissionError(f"{path}:{line}: a non-finite value ({' '.join(parts)})")
        k = len(rows)
        if abs(values[0] - k * expected.dt) > TIME_TOLERANCE:
            raise SubmissionError(
                f"{path}:{line}: t = {values[0]!r}, expected {round(k * expected.dt, 9)!r} (step {k}: t = k·dt)"
            )
        if k >= expected.horizon + 1:
            raise SubmissionError(f"{path}:{line}: pose {k + 1} is past the episode's {expected.horizon + 1} steps")
        rows.append((line, values))
    allowed = {expected.horizon + 1}
    if expected.finish_steps is not None:
        allowed.add(int(expected.finish_steps[vehicle]) + 1)
    if count is not None:
        allowed = {count}
    if len(rows) not in allowed:
        what = " or ".join(str(a) for a in sorted(allowed))
        raise SubmissionError(
            f"{path}: {len(rows)} poses, expected {what} (steps 0..{expected.horizon}"
            + (", or 0..the vehicle's finish step" if expected.finish_steps is not None and count is None else "")
            + (", as in its TUM file" if count is not None else "")
            + ")"
        )
    return rows


def _landmarks(path: Path, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
    if not path.is_file():
        raise SubmissionError(f"{path} is missing: the landmark map")
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SubmissionError(f"{path}: cannot read it: {exc}") from exc
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if header is None:
        raise SubmissionError(f"{path}:1: empty file, expected a header with id, estimate_x, estimate_y")
    header = [h.strip() for h in header]
    need = ("id", "estimate_x", "estimate_y")
    if any(c not in header for c in need):
        missing = [c for c in need if c not in header]
        raise SubmissionError(f"{path}:1: the header lacks {', '.join(missing)} (it has {', '.join(header)})")
    with_cov = all(c in header for c in COVARIANCE_COLUMNS)
    if any(c in header for c in COVARIANCE_COLUMNS) and not with_cov:
        raise SubmissionError(f"{path}:1: give all of {', '.join(COVARIANCE_COLUMNS)} or none")
    col = {c: header.index(c) for c in need + (COVARIANCE_COLUMNS if with_cov else ())}
    index = {int(v): j for j, v in enumerate(np.asarray(ids).tolist())}
    landmarks = np.full((len(index), 2), np.nan)
    covs = np.full((len(index), 2, 2), np.nan) if with_cov else None
    seen: dict[int, int] = {}
    for line, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise SubmissionError(f"{path}:{line}: {len(row)} columns, expected {len(header)} (the header's)")
        try:
            lm_id = int(row[col["id"]])
        except ValueError:
            raise SubmissionError(f"{path}:{line}: id {row[col['id']]!r} is not an integer") from None
        if lm_id not in index:
            raise SubmissionError(f"{path}:{line}: landmark id {lm_id} is not one the observer measured")
        if lm_id in seen:
            raise SubmissionError(f"{path}:{line}: landmark id {lm_id} repeats line {seen[lm_id]}")
        seen[lm_id] = line
        values = []
        for name in ("estimate_x", "estimate_y") + (COVARIANCE_COLUMNS if with_cov else ()):
            cell = row[col[name]].strip()
            try:
                v = float(cell)
            except ValueError:
                raise SubmissionError(f"{path}:{line}: {name} {cell!r} is not a number") from None
            if math.isinf(v) or (math.isnan(v) and not name.startswith("cov_")):
                raise SubmissionError(f"{path}:{line}: {name} is {cell}, expected a finite number")
            values.append(v)
        j = index[lm_id]
        landmarks[j] = values[:2]
        if covs is not None:
            cxx, cxy, cyy = values[2:]
            covs[j] = ((cxx, cxy), (cxy, cyy))
    missing = [i for i in index if i not in seen]
    if missing:
        raise SubmissionError(f"{path}: no row for landmark id {missing[0]} ({len(missing)} of {len(index)} missing)")
    return landmarks, covs


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _num(value: float) -> str:
    return repr(float(value))
