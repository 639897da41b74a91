"""Episode logs: everything an episode produced, saved to one file, and the part of it an
estimator may see (:meth:`EpisodeLog.problem`).

A log is one ``.npz`` file (NumPy's zip of arrays, no pickles) holding a JSON header
with the schema name and version, the config and the seed, and one array per field.
:meth:`EpisodeLog.save` writes it atomically (a temporary file renamed into place), so
an interrupted save never leaves a half-written log. :meth:`EpisodeLog.load` checks the
schema, version, every shape and dtype; a truncated, corrupted or foreign file raises
:class:`LogFormatError`.

Schema versions: 2 (current) adds the odometry returns and makes ``finish_steps``
mandatory. Version-1 files are read by migration (:meth:`EpisodeLog.load`).
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_open
from gtpslam_env.game import OBJECTIVE_FIELDS, Game, Observations
from gtpslam_env.measurements import LandmarkReturns, OdometryReturns, RelativeReturns, empty_odometry_returns
from gtpslam_env.scenario import nominal_initial_states, random_streams

SCHEMA = "gtpslam-env/episode-log"
SCHEMA_VERSION = 2
READABLE_VERSIONS = (1, 2)


class LogFormatError(ValueError):
    """A file that is not a valid gtpslam-env episode log (truncated, corrupted, foreign, or of another version)."""


@dataclass(frozen=True)
class Problem:
    """What an estimator is given: the observer's measurements, the initial-state knowledge
    and the nominal objectives (inside ``game``), and nothing of the ground truth beyond
    what the observer (ego) knows of itself: its initial state and its own objective.

    - ``game``: the nominal game, with the observer's own objective (its lane targets and
      cost σ's) its true one: the ego knows the plan it drives, as it knows its start
      (they differ only with driver variation). ``game.initial_std[i] == 0`` marks an initial state
      known exactly (held at ``game.initial_states[i]``): the observer's own, or every
      vehicle's with ``known_initial_states="all"``; the others are Gaussian priors
      around their nominal starts with σ ``initial_state_std``.
    - ``observations``: the observer's landmark, inter-vehicle and odometry returns. The
      landmark returns' ``landmark`` column is the problem's local index ``0 … M−1``.
    - ``n_landmarks`` ``M``: the landmarks the observer measured at least once; nothing is
      told of the others (neither their count nor their kinds). An estimate's
      ``landmarks`` is ``(M, 2)`` in this order.
    - ``landmark_kinds`` ``(M,)``: the kinds of those landmarks.
    - ``landmark_ids`` ``(M,)``: the log's ids of those landmarks (sorted), so an
      estimate can be scored against the log; estimators need not read it.
    - ``last_sensed_steps`` ``(N,)``: for the observer, its own finish step (the last
      step it drove, ``K`` if it drove to the end); for every other vehicle, the last
      step at which the observer sensed it (an inter-vehicle return), −1 if never. After
      it nothing is known of the vehicle: a vehicle that finished (crashed, left the road)
      or drove out of view may be dropped from the interaction terms from there on.
    """

    game: Game
    observations: Observations
    n_landmarks: int
    landmark_kinds: np.ndarray  # (M,) str
    observer: int
    landmark_ids: np.ndarray  # (M,) int, the log's landmark ids
    last_sensed_steps: np.ndarray  # (N,) int
    objectives: str = "nominal"  # "nominal" (the others' told objectives) | "true" (an oracle's problem)

    @property
    def n_players(self) -> int:
        return self.game.n_players

    @property
    def horizon(self) -> int:
        return self.game.horizon


@dataclass(frozen=True)
class EpisodeLog:
    """The record of one episode (ground truth and measurements).

    ``states`` ``(N, K+1, 3)`` are the true states ``x_0 … x_K``; ``controls`` ``(N, K)``
    the applied yaw rates. ``true_game`` holds the drivers' true objectives and initial
    states, ``nominal_game`` the objectives and initial-state knowledge an estimator is
    told. The returns hold every vehicle's measurements (``observer`` column).
    ``finish_steps`` ``(N,)``: the step at which each vehicle stopped driving (collision or
    leaving the road; ``K`` if it drove to the end). After it a vehicle neither senses nor
    is sensed, and its logged states coast on with zero yaw rate.
    ``odometry``: with ``ego_odometry_std`` set, each vehicle's applied yaw rates
    ``u_0 … u_{f−1}`` (the steps it drove, ``f`` its finish step) plus Gaussian noise of
    that σ; empty otherwise.
    """

    config: dict[str, Any]
    seed: int | None
    dt: float
    states: np.ndarray
    controls: np.ndarray
    landmarks: np.ndarray
    landmark_kinds: np.ndarray
    landmark_returns: LandmarkReturns
    relative_returns: RelativeReturns
    true_game: Game
    nominal_game: Game
    finish_steps: np.ndarray  # (N,) int
    odometry: OdometryReturns = field(default_factory=empty_odometry_returns)

    @property
    def n_vehicles(self) -> int:
        return int(self.states.shape[0])

    @property
    def ended_early(self) -> np.ndarray:
        """``(N,)`` bool: which vehicles stopped before the last step (crashed or left the road)."""
        return self.finish_steps < self.steps

    @property
    def steps(self) -> int:
        """The number of steps K played."""
        return int(self.controls.shape[1])

    def measured_landmarks(self, observer: int | None = None) -> np.ndarray:
        """Sorted ids of the landmarks ``observer`` (default: the config's) measured at least once:
        the landmarks of its :meth:`problem`, in order."""
        observer = self._observer(observer)
        lm = self.landmark_returns
        return np.unique(lm.landmark[lm.observer == observer]).astype(np.int64)

    def _observer(self, observer: int | None) -> int:
        observer = int(self.config["observer"] if observer is None else observer)
        if not 0 <= observer < self.n_vehicles:
            raise ValueError(f"observer {observer} is not a vehicle of this log: expected 0..{self.n_vehicles - 1}")
        return observer

    def problem(self, observer: int | None = None) -> Problem:
        """The estimation problem of ``observer`` (default: the config's): its returns, the
        nominal game cut to the steps played, and the initial-state knowledge.

        The observer's own start and objective are known exactly (its true ones: with
        ``driver_lane_offset_std`` / ``driver_weight_std`` set, the others' objectives are
        told nominal, its own is not hidden from itself); every other vehicle's
        start is a prior around its nominal start (config ``start_offsets``, ``start_lanes``)
        with σ ``initial_state_std``, unless ``known_initial_states`` is ``"all"`` (every start
        known). Only the landmarks the observer measured appear, re-indexed ``0 … M−1``
        (:attr:`Problem.landmark_ids` maps them back to the log's ids).
        """
        observer = self._observer(observer)
        lm = self.landmark_returns.select(self.landmark_returns.observer == observer)
        rel = self.relative_returns.select(self.relative_returns.observer == observer)
        odo = self.odometry.select(self.odometry.observer == observer)
        ids = np.unique(lm.landmark).astype(np.int64)
        lm = replace(lm, landmark=np.searchsorted(ids, lm.landmark).astype(np.int64))
        last = np.full(self.n_vehicles, -1, dtype=np.int64)
        np.maximum.at(last, rel.target, rel.step)
        last[observer] = self.finish_steps[observer]
        return Problem(
            game=self._told_game(observer),
            observations=Observations(lm, rel, odo),
            n_landmarks=int(ids.size),
            landmark_kinds=np.asarray(self.landmark_kinds)[ids].copy(),
            observer=observer,
            landmark_ids=ids,
            last_sensed_steps=last,
        )

    def oracle_problem(self, observer: int | None = None) -> Problem:
        """An ORACLE's problem: :meth:`problem` with every driver's told objective replaced by its
        TRUE one (lane targets and σ_lane, σ_heading, σ_control from :attr:`true_game`;
        ``objectives="true"``). The initial-state knowledge, the told dynamics σ and the
        measurements are :meth:`problem`'s. It reads the ground truth: the benchmark hands it
        only to estimators flagged ``reads_truth`` (``oracle-objectives``).
        """
        problem = self.problem(observer)
        game = replace(problem.game, **{name: np.array(getattr(self.true_game, name)) for name in OBJECTIVE_FIELDS})
        return replace(problem, game=game, objectives="true")

    def _told_game(self, observer: int) -> Game:
        """The nominal game with ``observer``'s knowledge: its own true start and objective."""
        g = self.nominal_game
        own = {name: np.array(getattr(g, name), dtype=float) for name in OBJECTIVE_FIELDS}
        for name in OBJECTIVE_FIELDS:  # the observer knows its own plan's objective, as it knows its start
            own[name][observer] = np.asarray(getattr(self.true_game, name))[observer]
        g = replace(g, **own)
        if observer == int(self.config["observer"]) or self.config["known_initial_states"] == "all":
            return g  # the scenario already told exactly this start knowledge (the observer's or every true start)
        initial = nominal_initial_states(self.config)
        std = np.broadcast_to(np.asarray(self.config["initial_state_std"], dtype=float), initial.shape).copy()
        initial[observer] = self.states[observer, 0]
        std[observer] = 0.0
        return replace(g, initial_states=initial, initial_std=std)

    @classmethod
    def from_episode(
        cls,
        *,
        config: dict[str, Any],
        seed: int | None,
        states: np.ndarray,
        controls: np.ndarray,
        landmarks: np.ndarray,
        landmark_kinds: np.ndarray,
        landmark_returns: LandmarkReturns,
        relative_returns: RelativeReturns,
        true_game: Game,
        nominal_game: Game,
        finish_steps: np.ndarray | None = None,
    ) -> EpisodeLog:
        """A log of the first ``K = controls.shape[1]`` steps (games cut to match);
        ``finish_steps`` defaults to every vehicle driving to the end.

        With ``config["ego_odometry_std"]`` set, the odometry returns are drawn here from the
        seed's ``"odometry"`` stream (:data:`gtpslam_env.scenario.STREAMS`): one draw per step
        and vehicle in step order, so a log cut at an earlier step holds the same values."""
        steps = int(np.shape(controls)[1])
        n = int(np.shape(states)[0])
        finish = np.full(n, steps, dtype=np.int64) if finish_steps is None else np.asarray(finish_steps, np.int64)
        odometry = _draw_odometry(config, seed, np.asarray(controls, dtype=float), finish)
        return cls(
            config=dict(config),
            seed=seed,
            dt=float(config["dt"]),
            states=np.array(states, dtype=float),
            controls=np.array(controls, dtype=float),
            landmarks=np.array(landmarks, dtype=float),
            landmark_kinds=np.asarray(landmark_kinds, dtype=str),
            landmark_returns=landmark_returns,
            relative_returns=relative_returns,
            true_game=_cut(true_game, steps),
            nominal_game=_cut(nominal_game, steps),
            finish_steps=finish.copy(),
            odometry=odometry,
        )

    # --- persistence ------------------------------------------------------------------

    def save(self, path: str | os.PathLike) -> Path:
        """Write the log to ``path`` (``.npz``) atomically; returns the path written."""
        path = Path(path)
        arrays = self._arrays()
        header = {"schema": SCHEMA, "version": SCHEMA_VERSION, "config": self.config, "seed": self.seed}
        arrays["header"] = np.array(json.dumps(header))
        with atomic_open(path, "wb") as fh:
            np.savez_compressed(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike) -> EpisodeLog:
        """Read a log written by :meth:`save`; raises :class:`LogFormatError` if it is not one.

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
        try:
            with np.load(path, allow_pickle=False) as data:
                arrays = {name: data[name] for name in data.files}
        except FileNotFoundError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
            raise LogFormatError(f"{path} is not a readable episode log (.npz): {exc}") from exc
        if not isinstance(arrays, dict) or "header" not in arrays:
            raise LogFormatError(f"{path} is not a gtpslam-env episode log: it has no header")
        try:
            header = json.loads(str(arrays.pop("header")))
        except (ValueError, TypeError) as exc:
            raise LogFormatError(f"{path}: the header is not valid JSON: {exc}") from exc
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
            return cls._from_arrays(header, arrays)
        except (KeyError, ValueError, TypeError, IndexError) as exc:
            raise LogFormatError(f"{path}: {exc}") from exc

    def _arrays(self) -> dict[str, np.ndarray]:
        out = {
            "states": self.states,
            "controls": self.controls,
            "landmarks": self.landmarks,
            "landmark_kinds": np.asarray(self.landmark_kinds, dtype=str),
            "finish_steps": np.asarray(self.finish_steps, dtype=np.int64),
        }
        records = (
            ("landmark_returns", self.landmark_returns),
            ("relative_returns", self.relative_returns),
            ("odometry", self.odometry),
        )
        for prefix, rec in records:
            for f in fields(rec):
                out[f"{prefix}/{f.name}"] = np.asarray(getattr(rec, f.name))
        for prefix, game in (("true_game", self.true_game), ("nominal_game", self.nominal_game)):
            for f in fields(game):
                if getattr(game, f.name) is not None:  # an optional term that is off is left out
                    out[f"{prefix}/{f.name}"] = np.asarray(getattr(game, f.name))
        return out

    @classmethod
    def _from_arrays(cls, header: dict[str, Any], a: dict[str, np.ndarray]) -> EpisodeLog:
        config = header["config"]
        if not isinstance(config, dict):
            raise ValueError("header config is not a dict")
        states = _check(a, "states", np.floating, ndim=3, last=3)
        n, k1 = states.shape[:2]
        controls = _check(a, "controls", np.floating, shape=(n, k1 - 1))
        landmarks = _check(a, "landmarks", np.floating, ndim=2, last=2)
        kinds = _check(a, "landmark_kinds", np.str_, shape=(landmarks.shape[0],))
        lm = _returns(a, "landmark_returns", LandmarkReturns, "landmark", n, k1, landmarks.shape[0])
        rel = _returns(a, "relative_returns", RelativeReturns, "target", n, k1, n)
        games = [_game(a, prefix, n, k1) for prefix in ("true_game", "nominal_game")]
        finish = _check(a, "finish_steps", np.integer, shape=(n,))
        if n and (finish.min() < 0 or finish.max() > k1 - 1):
            raise ValueError(f"finish_steps holds a step outside [0, {k1 - 1}]")
        odometry = _odometry(a, n, k1 - 1)
        return cls(
            config=config,
            seed=header.get("seed"),
            dt=float(config["dt"]),
            states=states,
            controls=controls,
            landmarks=landmarks,
            landmark_kinds=kinds,
            landmark_returns=lm,
            relative_returns=rel,
            true_game=games[0],
            nominal_game=games[1],
            finish_steps=finish,
            odometry=odometry,
        )


_KIND_NAMES = {np.floating: "a float dtype", np.integer: "an integer dtype", np.str_: "a string dtype"}


def _cut(game: Game, steps: int) -> Game:
    return game.window(0, steps)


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


def _draw_odometry(config: dict[str, Any], seed: int | None, controls: np.ndarray, finish: np.ndarray):
    """Each vehicle's applied yaw rates on the steps it drove plus N(0, σ²), σ = ``ego_odometry_std``."""
    sigma = config.get("ego_odometry_std")
    if sigma is None:
        return empty_odometry_returns()
    n, k = controls.shape
    noise = random_streams(seed)["odometry"].standard_normal((k, n)).T * float(sigma)  # step-major: prefix-stable
    vehicle, step = np.nonzero(np.arange(k)[None, :] < finish[:, None])
    return OdometryReturns(
        step=step.astype(np.int64),
        observer=vehicle.astype(np.int64),
        values=controls[vehicle, step] + noise[vehicle, step],
        std=np.full(step.shape, float(sigma)),
    )


def _migrate_v1(header: dict[str, Any], a: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Version-1 arrays as version 2 (see :meth:`EpisodeLog.load`)."""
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


def _speed(speed: np.ndarray, n: int) -> np.ndarray:
    """A game's speeds ``(n,)``: logs before per-vehicle speeds hold one scalar for all."""
    if speed.shape not in ((), (n,)):
        raise ValueError(f"array 'speed' has shape {speed.shape}: expected () or {(n,)}")
    return np.broadcast_to(speed, (n,)).astype(float)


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
    )


def _traffic_terms(a, prefix: str, n: int, k1: int) -> dict[str, Any]:
    """The proximity and road terms' fields (absent in logs of games without them: their defaults)."""
    out: dict[str, Any] = {}
    for name in ("proximity_length", "proximity_width", "sigma_proximity", "sigma_road"):
        if f"{prefix}/{name}" in a:
            out[name] = float(_check(a, f"{prefix}/{name}", np.floating, shape=()))
    for name in ("road_low", "road_high"):
        if f"{prefix}/{name}" in a:
            out[name] = _check(a, f"{prefix}/{name}", np.floating, shape=(n, k1))
    return out
