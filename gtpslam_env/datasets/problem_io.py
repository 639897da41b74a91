"""Problem files: an estimation :class:`~gtpslam_env.problem.Problem` alone, as one ``.npz``.

The public part of a ``test`` split holds one problem file per episode: what an estimator
is given (the observer's returns, the told game with its initial-state knowledge, the
measured landmarks' ids and kinds, the last sensed steps) and nothing else: no states, no
controls, no landmark positions, no true objectives, no seed. :func:`read_problem` returns a
:class:`~gtpslam_env.problem.Problem` that every estimator takes (``estimators.run(spec,
problem)``), with no :class:`~gtpslam_env.log.EpisodeLog` needed.

The format is an episode log's (:mod:`gtpslam_env.log_io`): NumPy's zip of arrays without
pickles, a JSON ``header`` (schema ``gtpslam-env/problem``, version 1, the observer, the
number of landmarks, the config of the scenario), one array per field, ``game/<field>``,
``landmark_returns/<column>``, ``relative_returns/<column>``, ``odometry/<column>``. The
drivers' model is optional (files written before it lack it and read as not told): the header's
``drivers`` and ``feedback_law`` (the feedback drivers' clip and re-linearisation), the arrays
``process_noise_std``, ``planning_dynamics_std``, ``nominal_starts``
(the nominal starts are the scenario's, not the perturbed truth). The arrays
are checked on reading by the log reader's own checks (shapes, dtypes, finite values,
indices in range); a file that fails them raises :class:`ProblemFormatError` naming it.
Written atomically.
"""

from __future__ import annotations

import json
import os
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env import log_io
from gtpslam_env.atomic import atomic_open
from gtpslam_env.game import Measurements
from gtpslam_env.log_io import LogFormatError
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns
from gtpslam_env.problem import Problem, check_feedback_law
from gtpslam_env.road import RingRoad, Road, StraightRoad

SCHEMA = "gtpslam-env/problem"
SCHEMA_VERSION = 1


# the Problem fields that tell the drivers' model (optional arrays of a problem file)
DRIVER_MODEL_ARRAYS = ("process_noise_std", "planning_dynamics_std", "nominal_starts")


class ProblemFormatError(LogFormatError):
    """A file that is not a valid gtpslam-env problem file (truncated, corrupted, foreign, another version)."""


def problem_arrays(problem: Problem) -> dict[str, np.ndarray]:
    """Every array a problem file holds, by its name in the file (the header aside)."""
    if problem.objectives != "nominal":
        raise ValueError(
            f"a problem file holds a problem with the told (nominal) objectives, not objectives={problem.objectives!r}"
        )
    out: dict[str, np.ndarray] = {
        "landmark_kinds": np.asarray(problem.landmark_kinds, dtype=str),
        "landmark_ids": np.asarray(problem.landmark_ids, dtype=np.int64),
        "last_sensed_steps": np.asarray(problem.last_sensed_steps, dtype=np.int64),
    }
    obs = problem.measurements
    for prefix, rec in (
        ("landmark_returns", obs.landmark_returns),
        ("relative_returns", obs.relative_returns),
        ("odometry", obs.odometry),
    ):
        for f in fields(rec):
            out[f"{prefix}/{f.name}"] = np.asarray(getattr(rec, f.name))
    for name in DRIVER_MODEL_ARRAYS:  # the drivers' model, when told (optional: older files lack it)
        value = getattr(problem, name)
        if value is not None:
            out[name] = np.asarray(value, dtype=float)
    for f in fields(problem.game):
        if f.name in log_io.SPEED_CHANNEL_FIELDS:  # off in every Problem (it refuses the speed channel): not written
            continue
        if f.name in log_io.ROAD_BARRIER_FIELDS and not problem.game.road_barrier:  # off: not written (as in a log)
            continue
        value = getattr(problem.game, f.name)
        if value is not None:  # an optional term that is off is left out (as in an episode log)
            out[f"game/{f.name}"] = np.asarray(value)
    return out


def write_problem(problem: Problem, path: str | os.PathLike, config: dict[str, Any] | None = None) -> Path:
    """Write ``problem`` to ``path`` (``.npz``) atomically, with ``config`` (the scenario's, no seed) in its header."""
    path = Path(path)
    arrays = problem_arrays(problem)
    header = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "observer": int(problem.observer),
        "n_landmarks": int(problem.n_landmarks),
        "road": _road_header(problem.road),
        "config": config or {},
    }
    if problem.drivers is not None:
        header["drivers"] = problem.drivers
    if problem.feedback_law is not None:
        header["feedback_law"] = dict(problem.feedback_law)
    arrays["header"] = np.array(json.dumps(header))
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def read_problem_header(path: str | os.PathLike) -> dict[str, Any]:
    """The JSON header of the problem file ``path`` (schema, version, observer, n_landmarks, config)."""
    return _load(Path(path))[0]


def read_problem(path: str | os.PathLike) -> Problem:
    """The :class:`~gtpslam_env.problem.Problem` in the file ``path`` (written by :func:`write_problem`);
    :class:`ProblemFormatError` if it is not one, naming the file and what is wrong."""
    path = Path(path)
    header, a = _load(path)
    try:
        init = a.get("game/initial_states")
        targets = a.get("game/lane_targets")
        if init is None or targets is None or init.ndim != 2 or targets.ndim != 2:
            raise ValueError("the game's initial_states / lane_targets are missing or not 2-D")
        n, k1 = int(init.shape[0]), int(targets.shape[1])
        game = log_io._game(a, "game", n, k1)
        m = header.get("n_landmarks")
        if isinstance(m, bool) or not isinstance(m, int) or m < 0:
            raise ValueError(f"header n_landmarks = {m!r} is not a count")
        observer = header.get("observer")
        if isinstance(observer, bool) or not isinstance(observer, int) or not 0 <= observer < n:
            raise ValueError(f"header observer = {observer!r} is not a vehicle 0..{n - 1}")
        lm = log_io._returns(a, "landmark_returns", LandmarkReturns, "landmark", n, k1, m)
        rel = log_io._returns(a, "relative_returns", RelativeReturns, "target", n, k1, n)
        odometry = log_io._odometry(a, n, k1 - 1)
        kinds = log_io._check(a, "landmark_kinds", np.str_, shape=(m,))
        ids = log_io._check(a, "landmark_ids", np.integer, shape=(m,))
        last = log_io._check(a, "last_sensed_steps", np.integer, shape=(n,))
        if m and (np.any(np.diff(ids) <= 0) or ids.min() < 0):
            raise ValueError("landmark_ids are not distinct ids >= 0 in ascending order")
        if n and (last.min() < -1 or last.max() > k1 - 1):
            raise ValueError(f"last_sensed_steps holds a step outside [-1, {k1 - 1}]")
        road = _road_from_header(header.get("road"))
        drivers = log_io._drivers(header.get("drivers"))
        feedback_law = check_feedback_law(header.get("feedback_law"))
        shapes = {"process_noise_std": (3,), "planning_dynamics_std": (3,), "nominal_starts": (n, 3)}
        told = {name: log_io._check(a, name, np.floating, shape=shapes[name]) if name in a else None for name in shapes}
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise ProblemFormatError(f"{path}: {exc}") from exc
    return Problem(
        game=game,
        measurements=Measurements(lm, rel, odometry),
        n_landmarks=m,
        landmark_kinds=kinds,
        observer=observer,
        landmark_ids=ids.astype(np.int64),
        last_sensed_steps=last.astype(np.int64),
        road=road,
        drivers=drivers,
        feedback_law=feedback_law,
        **told,
    )


def _road_header(road: Road | None) -> dict[str, Any] | None:
    """The road description as JSON (:mod:`gtpslam_env.road`; ``None`` for none)."""
    if road is None:
        return None
    out: dict[str, Any] = {
        "shape": "ring" if isinstance(road, RingRoad) else "straight",
        "lane_centers": [float(c) for c in road.lane_centers],
        "lane_width": float(road.lane_width),
    }
    if isinstance(road, RingRoad):
        out["radius"] = float(road.radius)
    else:
        out["ramp_end"] = None if road.ramp_end is None else float(road.ramp_end)
    return out


def _road_from_header(value: Any) -> Road | None:
    """The inverse of :func:`_road_header`; ``ValueError`` naming what is wrong."""
    if value is None:
        return None
    if not isinstance(value, dict) or value.get("shape") not in ("straight", "ring"):
        raise ValueError(f"header road = {value!r} is not a road description (shape 'straight' or 'ring')")
    try:
        centers = np.asarray(value["lane_centers"], dtype=float)
        width = float(value["lane_width"])
        if value["shape"] == "ring":
            return RingRoad(float(value["radius"]), centers, width)
        ramp = value.get("ramp_end")
        return StraightRoad(centers, width, None if ramp is None else float(ramp))
    except (KeyError, TypeError) as exc:
        raise ValueError(f"header road = {value!r} lacks or mistypes {exc}") from exc


def _load(path: Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    header, arrays = log_io.read_npz_with_header(path, "problem file", ProblemFormatError)
    if not isinstance(header, dict) or header.get("schema") != SCHEMA:
        schema = header.get("schema") if isinstance(header, dict) else None
        raise ProblemFormatError(f"{path} is not a gtpslam-env problem file (schema {schema!r})")
    if header.get("version") != SCHEMA_VERSION:
        raise ProblemFormatError(
            f"{path} has problem-file version {header.get('version')!r}; "
            f"this gtpslam-env reads version {SCHEMA_VERSION}"
        )
    return header, arrays
