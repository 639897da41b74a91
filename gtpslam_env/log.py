"""Episode logs: everything an episode produced, saved to one file, and the part of it an
estimator may see (:meth:`EpisodeLog.problem`).

A log is one ``.npz`` file (NumPy's zip of arrays, no pickles) holding a JSON header
with the schema name and version, the config and the seed, and one array per field.
:meth:`EpisodeLog.save` writes it atomically (a temporary file renamed into place), so
an interrupted save never leaves a half-written log. :meth:`EpisodeLog.load` checks the
schema, version, every shape and dtype; a truncated, corrupted or foreign file raises
:class:`LogFormatError`.
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_open
from gtpslam_env.game import Game, Observations
from gtpslam_env.measurements import LandmarkReturns, RelativeReturns

SCHEMA = "gtpslam-env/episode-log"
SCHEMA_VERSION = 1


class LogFormatError(ValueError):
    """A file that is not a valid gtpslam-env episode log (truncated, corrupted, foreign, or of another version)."""


@dataclass(frozen=True)
class Problem:
    """What an estimator is given: the observer's measurements, the initial-state knowledge
    and the nominal objectives (inside ``game``), and nothing of the ground truth beyond
    the observer's (ego's) initial state.

    ``game.initial_std[i] == 0`` marks an initial state that is known exactly.
    """

    game: Game
    observations: Observations
    n_landmarks: int
    landmark_kinds: np.ndarray  # (L,) str
    observer: int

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

    def problem(self, observer: int | None = None) -> Problem:
        """The estimation problem: the ``observer``'s returns (default: the config's) and
        the nominal game, cut to the steps played."""
        observer = int(self.config["observer"] if observer is None else observer)
        if not 0 <= observer < self.n_vehicles:
            raise ValueError(f"observer {observer} is not a vehicle of this log: expected 0..{self.n_vehicles - 1}")
        lm = self.landmark_returns
        rel = self.relative_returns
        return Problem(
            game=self.nominal_game,
            observations=Observations(lm.select(lm.observer == observer), rel.select(rel.observer == observer)),
            n_landmarks=int(self.landmarks.shape[0]),
            landmark_kinds=self.landmark_kinds.copy(),
            observer=observer,
        )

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
        ``finish_steps`` defaults to every vehicle driving to the end."""
        steps = int(np.shape(controls)[1])
        n = int(np.shape(states)[0])
        finish = np.full(n, steps, dtype=np.int64) if finish_steps is None else np.asarray(finish_steps, np.int64)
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
        """Read a log written by :meth:`save`; raises :class:`LogFormatError` if it is not one."""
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
        if header.get("version") != SCHEMA_VERSION:
            raise LogFormatError(
                f"{path} has episode-log version {header.get('version')!r}; "
                f"this gtpslam-env reads version {SCHEMA_VERSION}"
            )
        try:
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
        for prefix, rec in (("landmark_returns", self.landmark_returns), ("relative_returns", self.relative_returns)):
            for f in fields(rec):
                out[f"{prefix}/{f.name}"] = np.asarray(getattr(rec, f.name))
        for prefix, game in (("true_game", self.true_game), ("nominal_game", self.nominal_game)):
            for f in fields(game):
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
        )


_KIND_NAMES = {np.floating: "a float dtype", np.integer: "an integer dtype", np.str_: "a string dtype"}


def _cut(game: Game, steps: int) -> Game:
    return replace(game, lane_targets=np.asarray(game.lane_targets)[:, : steps + 1].copy())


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


def _game(a, prefix: str, n: int, k1: int) -> Game:
    def f(name, **kw):
        return _check(a, f"{prefix}/{name}", np.floating, **kw)

    interactions = a.get(f"{prefix}/interactions")
    if interactions is None or interactions.dtype != np.bool_ or interactions.shape != ():
        raise ValueError(f"array {prefix + '/interactions'!r} is missing or not a boolean scalar")
    return Game(
        speed=float(f("speed", shape=())),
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
    )
