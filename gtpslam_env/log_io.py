"""Episode-log files: the ``.npz`` schema, its checks and the migration of older versions.

A log is one ``.npz`` file (NumPy's zip of arrays, no pickles) holding a JSON header
with the schema name and version, the config and the seed, and one array per field.
:func:`write` writes it atomically (a temporary file renamed into place), so an
interrupted save never leaves a half-written log. :func:`read` checks the schema, version,
every shape and dtype; a truncated, corrupted or foreign file raises :class:`LogFormatError`.
:meth:`gtpslam_env.log.EpisodeLog.save` and ``EpisodeLog.load`` call them.

The header may name how the vehicles were driven (``drivers``, e.g. ``"open-loop"``; optional
in every version: a file without it reads as ``drivers=None``, not recorded), and with feedback
drivers the parameters of their law (``feedback_law``, keys of
:data:`gtpslam_env.problem.FEEDBACK_LAW_KEYS`; optional too: absent reads as ``None``, their defaults).
Schema versions: 5 (current) adds the road barrier (``road_barrier_width``, ``road_barrier_inset``,
``sigma_road_barrier``, ``road_barrier_relax``: written for games with it on only, absent reads as off); a log
without it is written as in version 4. Version 4 added the speed channel (``longitudinal = "acceleration"``): its games'
``longitudinal``, ``sigma_speed``, ``sigma_accel`` and ``initial_speed`` (present then, and required), and
``controls`` ``(N, K, 2)`` of each step's yaw rate and speed; a log without the speed channel is written as in
version 3. Version 3 added a curved road's frames to the games (``road_frames``,
``control_ref``: present when the config's ``road_shape`` is not straight, and required then);
2 added the odometry returns and made ``finish_steps`` mandatory. Version-2 and version-3 files are
version-4 files without the speed channel, and version-2 to version-4 files are version-5 files without the road
barrier (read as they are); version-1 files are read by migration
(:func:`read`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_open
from gtpslam_env.game import Game
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns
from gtpslam_env.problem import check_feedback_law

SCHEMA = "gtpslam-env/episode-log"
SCHEMA_VERSION = 5
READABLE_VERSIONS = (1, 2, 3, 4, 5)


class LogFormatError(ValueError):
    """A file that is not a valid gtpslam-env episode log (truncated, corrupted, foreign, or of another version)."""


# Game fields of the speed channel (gtpslam_env.game): written for its games only (schema version 4)
SPEED_CHANNEL_FIELDS = ("longitudinal", "sigma_speed", "sigma_accel", "initial_speed")
# Game fields of the road barrier (gtpslam_env.game): written for its games only (schema version 5)
ROAD_BARRIER_FIELDS = ("road_barrier_width", "road_barrier_inset", "sigma_road_barrier", "road_barrier_relax")


def write(log: Any, path: str | os.PathLike) -> Path:
    """Write the episode log ``log`` to ``path`` (``.npz``) atomically; returns the path written."""
    path = Path(path)
    arrays = _arrays(log)
    header = {"schema": SCHEMA, "version": SCHEMA_VERSION, "config": log.config, "seed": log.seed}
    if getattr(log, "drivers", None) is not None:  # optional: files without it read as "not recorded"
        header["drivers"] = log.drivers
    if getattr(log, "feedback_law", None) is not None:  # optional likewise
        header["feedback_law"] = dict(log.feedback_law)
    arrays["header"] = np.array(json.dumps(header))
    with atomic_open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return path


def read_npz_with_header(path: Path, what: str, error: type[Exception]) -> tuple[Any, dict[str, np.ndarray]]:
    """The JSON ``header`` and the other arrays of the ``.npz`` file ``path`` (a ``what``: "episode
    log", "problem file"); ``error`` naming the file if it is unreadable or has no valid header."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except FileNotFoundError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
        raise error(f"{path} is not a readable {what} (.npz): {exc}") from exc
    if "header" not in arrays:
        raise error(f"{path} is not a gtpslam-env {what}: it has no header")
    try:
        header = json.loads(str(arrays.pop("header")))
    except (ValueError, TypeError) as exc:
        raise error(f"{path}: the header is not valid JSON: {exc}") from exc
    return header, arrays


def read(path: str | os.PathLike) -> dict[str, Any]:
    """The fields of the :class:`~gtpslam_env.log.EpisodeLog` in the file ``path`` (written by
    :func:`write`), as keyword arguments; raises :class:`LogFormatError` if it is not one.

    Version-1 files are migrated: they have no odometry (it did not exist; the log gets
    none) and, if written before ``finish_steps`` was recorded, no finish steps. Those
    are recovered from the returns: in version 1 inter-vehicle sensing was unlimited, so
    every driving vehicle sensed and was sensed by every other driving vehicle at every
    step. A vehicle's finish step is then the last step at which it appears in any
    inter-vehicle return (as observer or target), except for the one that drove on after
    the others stopped, which drove until the log ends (``K``: the episode ends when the
    last vehicle stops). If several were last seen together before ``K``, the one that
    drove on is the one with a landmark return or a non-zero yaw rate after that step (a
    finished vehicle coasts with zero yaw rate). A version-1 file without
    ``finish_steps`` whose config limits inter-vehicle sensing, or where that vehicle is
    ambiguous, cannot be migrated and raises :class:`LogFormatError` saying so.
    """
    path = Path(path)
    header, arrays = read_npz_with_header(path, "episode log", LogFormatError)
    if not isinstance(header, dict) or header.get("schema") != SCHEMA:
        raise LogFormatError(f"{path} is not a gtpslam-env episode log (schema {header.get('schema')!r})")
    version = header.get("version")
    if version not in READABLE_VERSIONS:
        raise LogFormatError(
            f"{path} has episode-log version {version!r}; this gtpslam-env reads versions "
            f"{', '.join(map(str, READABLE_VERSIONS))}: re-record the episode with this version"
        )
    try:
        if version == 1:
            arrays = _migrate_v1(header, arrays)
        return _fields(header, arrays)
    except (KeyError, ValueError, TypeError, IndexError) as exc:
        raise LogFormatError(f"{path}: {exc}") from exc


def _arrays(log: Any) -> dict[str, np.ndarray]:
    out = {
        "states": log.states,
        "controls": log.controls,
        "landmarks": log.landmarks,
        "landmark_kinds": np.asarray(log.landmark_kinds, dtype=str),
        "finish_steps": np.asarray(log.finish_steps, dtype=np.int64),
    }
    records = (
        ("landmark_returns", log.landmark_returns),
        ("relative_returns", log.relative_returns),
        ("odometry", log.odometry),
    )
    for prefix, rec in records:
        for f in fields(rec):
            out[f"{prefix}/{f.name}"] = np.asarray(getattr(rec, f.name))
    for prefix, game in (("true_game", log.true_game), ("nominal_game", log.nominal_game)):
        for f in fields(game):
            if f.name in SPEED_CHANNEL_FIELDS and not game.speed_channel:  # off: not written (read as the defaults)
                continue
            if f.name in ROAD_BARRIER_FIELDS and not game.road_barrier:  # likewise
                continue
            if getattr(game, f.name) is not None:  # an optional term that is off is left out
                out[f"{prefix}/{f.name}"] = np.asarray(getattr(game, f.name))
    return out


def _fields(header: dict[str, Any], a: dict[str, np.ndarray]) -> dict[str, Any]:
    config = header["config"]
    if not isinstance(config, dict):
        raise ValueError("header config is not a dict")
    states = _check(a, "states", np.floating, ndim=3, last=3)
    n, k1 = states.shape[:2]
    landmarks = _check(a, "landmarks", np.floating, ndim=2, last=2)
    kinds = _check(a, "landmark_kinds", np.str_, shape=(landmarks.shape[0],))
    lm = _returns(a, "landmark_returns", LandmarkReturns, "landmark", n, k1, landmarks.shape[0])
    rel = _returns(a, "relative_returns", RelativeReturns, "target", n, k1, n)
    games = [_game(a, prefix, n, k1) for prefix in ("true_game", "nominal_game")]
    if games[0].longitudinal != games[1].longitudinal:
        raise ValueError("the true and nominal games have different longitudinal models: re-record the episode")
    # the speed channel's controls are (ω_k, v_k) pairs
    controls = _check(a, "controls", np.floating, shape=(n, k1 - 1) + ((2,) if games[0].speed_channel else ()))
    shape = config.get("road_shape", "straight")
    if any(g.curved != (shape != "straight") for g in games):
        raise ValueError(
            f"the config's road_shape is {shape!r} but the games {'lack' if shape != 'straight' else 'have'} "
            "road frames (road_frames, control_ref): the file is inconsistent, re-record the episode"
        )
    finish = _check(a, "finish_steps", np.integer, shape=(n,))
    if n and (finish.min() < 0 or finish.max() > k1 - 1):
        raise ValueError(f"finish_steps holds a step outside [0, {k1 - 1}]")
    odometry = _odometry(a, n, k1 - 1)
    return {
        "config": config,
        "seed": header.get("seed"),
        "drivers": _drivers(header.get("drivers")),
        "feedback_law": check_feedback_law(header.get("feedback_law")),
        "dt": float(config["dt"]),
        "states": states,
        "controls": controls,
        "landmarks": landmarks,
        "landmark_kinds": kinds,
        "landmark_returns": lm,
        "relative_returns": rel,
        "true_game": games[0],
        "nominal_game": games[1],
        "finish_steps": finish,
        "odometry": odometry,
    }


def _drivers(value: Any) -> str | None:
    """The header's optional ``drivers`` (how the episode's vehicles were driven), ``None`` if absent."""
    if value is None or isinstance(value, str):
        return value
    raise ValueError(f"header drivers must be a string, got {value!r}")


_KIND_NAMES = {np.floating: "a float dtype", np.integer: "an integer dtype", np.str_: "a string dtype"}


def _check(
    a: dict[str, np.ndarray],
    name: str,
    kind: type,
    *,
    shape: tuple[int, ...] | None = None,
    ndim: int | None = None,
    last: int | None = None,
) -> np.ndarray:
    if name not in a:
        raise KeyError(f"missing array {name!r}")
    arr = a[name]
    if not np.issubdtype(arr.dtype, kind):
        raise TypeError(f"array {name!r} has dtype {arr.dtype}, expected {_KIND_NAMES[kind]}")
    if shape is not None and arr.shape != shape:
        raise ValueError(f"array {name!r} has shape {arr.shape}, expected {shape}")
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"array {name!r} has {arr.ndim} dimensions, expected {ndim}")
    if last is not None and arr.shape[-1] != last:
        raise ValueError(f"array {name!r} has shape {arr.shape}, expected last dimension {last}")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr)):
        raise ValueError(f"array {name!r} holds non-finite values")
    return arr


def _returns(a, prefix: str, cls, index_name: str, n: int, k1: int, n_index: int):
    step = _check(a, f"{prefix}/step", np.integer, ndim=1)
    m = step.shape[0]
    observer = _check(a, f"{prefix}/observer", np.integer, shape=(m,))
    index = _check(a, f"{prefix}/{index_name}", np.integer, shape=(m,))
    values = _check(a, f"{prefix}/values", np.floating, shape=(m, 2))
    std = _check(a, f"{prefix}/std", np.floating, shape=(m, 2))
    for col, hi in ((step, k1), (observer, n), (index, n_index)):
        if m and (col.min() < 0 or col.max() >= hi):
            raise ValueError(f"{prefix} holds an index outside [0, {hi - 1}]")
    return cls(step, observer, index, values, std)


def _odometry(a, n: int, k: int) -> OdometryReturns:
    step = _check(a, "odometry/step", np.integer, ndim=1)
    m = step.shape[0]
    observer = _check(a, "odometry/observer", np.integer, shape=(m,))
    values = _check(a, "odometry/values", np.floating, shape=(m,))
    std = _check(a, "odometry/std", np.floating, shape=(m,))
    for col, hi in ((step, k), (observer, n)):
        if m and (col.min() < 0 or col.max() >= hi):
            raise ValueError(f"odometry holds an index outside [0, {hi - 1}]")
    if m and std.min() <= 0:
        raise ValueError("odometry holds a non-positive σ")
    return OdometryReturns(step, observer, values, std)


def _migrate_v1(header: dict[str, Any], a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Version-1 arrays as version 2 (see :func:`read`)."""
    a = dict(a)
    empty = np.zeros(0, dtype=np.int64)
    for name, value in (("step", empty), ("observer", empty), ("values", np.zeros(0)), ("std", np.zeros(0))):
        a.setdefault(f"odometry/{name}", value)
    if "finish_steps" in a:
        return a
    config = header.get("config") or {}
    if any(config.get(key) is not None for key in ("vehicle_sensing_range", "vehicle_field_of_view")):
        raise ValueError(
            "this version-1 log has no finish_steps and limits inter-vehicle sensing, so they cannot be "
            "recovered: re-record the episode with this gtpslam-env"
        )
    states = _check(a, "states", np.floating, ndim=3, last=3)
    n, k = states.shape[0], states.shape[1] - 1
    controls = _check(a, "controls", np.floating, shape=(n, k))
    step = _check(a, "relative_returns/step", np.integer, ndim=1)
    last = np.full(n, -1, dtype=np.int64)
    for column in ("observer", "target"):
        index = _check(a, f"relative_returns/{column}", np.integer, shape=step.shape)
        np.maximum.at(last, index, step)
    finish = last.copy()
    seen_last = np.flatnonzero(last == last.max()) if n else last
    if n and last.max() < k and seen_last.size > 1:
        # several vehicles were last seen together at step M < K: at most one drove on (alone,
        # unseen); it is the one that sensed a landmark or steered after M
        lm_step = _check(a, "landmark_returns/step", np.integer, ndim=1)
        lm_observer = _check(a, "landmark_returns/observer", np.integer, shape=lm_step.shape)
        m = int(last.max())
        drove = [i for i in seen_last if np.any(lm_step[lm_observer == i] > m) or np.any(controls[i, m:] != 0.0)]
        if len(drove) != 1:
            raise ValueError(
                f"this version-1 log has no finish_steps and vehicles {seen_last.tolist()} were last seen together "
                f"at step {m}, so which one drove on cannot be recovered: re-record the episode with this gtpslam-env"
            )
        seen_last = np.array(drove)
    finish[seen_last] = k
    a["finish_steps"] = finish
    return a


def _game(a, prefix: str, n: int, k1: int) -> Game:
    def f(name, **kw):
        return _check(a, f"{prefix}/{name}", np.floating, **kw)

    interactions = a.get(f"{prefix}/interactions")
    if interactions is None or interactions.dtype != np.bool_ or interactions.shape != ():
        raise ValueError(f"array {prefix + '/interactions'!r} is missing or not a boolean scalar")
    return Game(
        speed=_speed(f("speed"), n),
        dt=float(f("dt", shape=())),
        lane_targets=f("lane_targets", shape=(n, k1)),
        sigma_lane=f("sigma_lane", shape=(n,)),
        sigma_heading=f("sigma_heading", shape=(n,)),
        sigma_control=f("sigma_control", shape=(n,)),
        sigma_dynamics=f("sigma_dynamics", shape=(3,)),
        sigma_interaction=float(f("sigma_interaction", shape=())),
        initial_states=f("initial_states", shape=(n, 3)),
        initial_std=f("initial_std", shape=(n, 3)),
        interactions=bool(interactions),
        **_traffic_terms(a, prefix, n, k1),
        **_speed_channel_terms(a, prefix, n),
    )


def _speed_channel_terms(a, prefix: str, n: int) -> dict[str, Any]:
    """The speed channel's game fields (version 4; absent: the constant-speed game, their defaults)."""
    name = f"{prefix}/longitudinal"
    if name not in a:
        for field_name in SPEED_CHANNEL_FIELDS[1:]:
            if f"{prefix}/{field_name}" in a:
                raise ValueError(f"array {prefix + '/' + field_name!r} is the speed channel's: {name!r} is missing")
        return {}
    longitudinal = a[name]
    if longitudinal.dtype.kind != "U" or longitudinal.shape != () or str(longitudinal) != "acceleration":
        raise ValueError(f"array {name!r} must be the string 'acceleration', got {longitudinal!r}")
    return {
        "longitudinal": "acceleration",
        "sigma_speed": float(_check(a, f"{prefix}/sigma_speed", np.floating, shape=())),
        "sigma_accel": float(_check(a, f"{prefix}/sigma_accel", np.floating, shape=())),
        "initial_speed": _check(a, f"{prefix}/initial_speed", np.floating, shape=(n,)),
    }


def _speed(speed: np.ndarray, n: int) -> np.ndarray:
    """A game's speeds ``(n,)``: logs before per-vehicle speeds hold one scalar for all."""
    if speed.shape not in ((), (n,)):
        raise ValueError(f"array 'speed' has shape {speed.shape}: expected () or {(n,)}")
    return np.broadcast_to(speed, (n,)).astype(float)


def _traffic_terms(a, prefix: str, n: int, k1: int) -> dict[str, Any]:
    """The proximity, contact and road terms' fields, the road barrier's among them (absent in logs of games without
    them: their defaults)."""
    out: dict[str, Any] = {}
    for name in (
        "proximity_length",
        "proximity_width",
        "sigma_proximity",
        "sigma_road",
        "contact_length",
        "contact_width",
        "sigma_contact",
        *ROAD_BARRIER_FIELDS,
    ):
        if f"{prefix}/{name}" in a:
            out[name] = float(_check(a, f"{prefix}/{name}", np.floating, shape=()))
    for name in ("road_low", "road_high"):
        if f"{prefix}/{name}" in a:
            out[name] = _check(a, f"{prefix}/{name}", np.floating, shape=(n, k1))
    if f"{prefix}/road_frames" in a or f"{prefix}/control_ref" in a:  # a curved road (version 3)
        out["road_frames"] = _check(a, f"{prefix}/road_frames", np.floating, shape=(n, k1, 3))
        out["control_ref"] = _check(a, f"{prefix}/control_ref", np.floating, shape=(n, k1 - 1))
    return out
