"""The estimation problem: what an estimator is given (:class:`Problem`), and the cut of a
game or a problem to its first ``k`` steps (:func:`cut_game`, :func:`cut_problem`)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from gtpslam_env.game import Game, Measurements
from gtpslam_env.measurements import LandmarkReturns
from gtpslam_env.road import Road

# the feedback drivers' law parameters a problem tells (agents.feedback.FeedbackNash's arguments)
FEEDBACK_LAW_KEYS = (
    "max_yaw_rate",
    "relinearise_ratio",
    "relinearise_distance",
    "relinearise_horizon",
    "relinearise_iterations",
)


def check_feedback_law(value: Any) -> dict[str, float | int] | None:
    """``value`` as a feedback-law dict (keys of :data:`FEEDBACK_LAW_KEYS`, finite numbers), or
    ``None``; :class:`ValueError` naming an unknown key or a value that is not a number. The
    values' ranges are checked where they are used (:class:`agents.feedback.FeedbackNash`)."""
    if value is None:
        return None
    if not isinstance(value, Mapping):
        raise ValueError(f"the feedback law must be a mapping of {', '.join(FEEDBACK_LAW_KEYS)}, got {value!r}")
    out: dict[str, float | int] = {}
    for key, v in value.items():
        if key not in FEEDBACK_LAW_KEYS:
            raise ValueError(f"unknown feedback-law key {key!r}: expected one of {', '.join(FEEDBACK_LAW_KEYS)}")
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not np.isfinite(v):
            raise ValueError(f"feedback-law {key} must be a finite number, got {v!r}")
        out[key] = int(v) if isinstance(v, (int, np.integer)) else float(v)
    return out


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
    - ``measurements``: the observer's landmark, inter-vehicle and odometry returns. The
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
    - ``road``: the road description (:mod:`gtpslam_env.road`: a :class:`~gtpslam_env.road.StraightRoad`
      or :class:`~gtpslam_env.road.RingRoad`) the game's lane targets and road frames refer to; a
      straight-road estimator may ignore it (its game has no frames there).
    - ``drivers``: how the drivers drive their plans (``"open-loop"``: replayed; ``"feedback"``:
      their feedback Nash strategy; :data:`gtpslam_env.benchmark.presets.DRIVERS`), ``None`` if
      not told (a log that did not record it). ``process_noise_std`` ``(3,)``: the world's
      per-step process noise σ (x [m], y [m], θ [rad]), ``None`` if not told.
      ``planning_dynamics_std`` ``(3,)``: the dynamics σ the drivers plan with (config
      ``sigma_dynamics``; ``game.sigma_dynamics`` adds the process noise to it, for a model
      that charges the game on the actual trajectories), ``None`` if not told.
      ``nominal_starts`` ``(N, 3)``: the scenario's unperturbed starts (config ``start_offsets``,
      ``start_lanes``), which feedback drivers plan from; for the others they are the prior
      means, for the observer they differ from its known actual start. ``None`` if not told. The
      plan-deviation model (:mod:`estimators.plan_deviation`) reads both, so that it does not
      rely on defaults that may not match the world; a kind it cannot represent raises.
      ``feedback_law``: the feedback drivers' law parameters (keys of :data:`FEEDBACK_LAW_KEYS`:
      the yaw-rate clip and the re-linearisation trigger and window of
      :class:`agents.feedback.FeedbackNash`); a key left out (or ``None``, not told: a log recorded
      before they were) means that class's default, and the config's ``max_yaw_rate``.
    """

    game: Game
    measurements: Measurements
    n_landmarks: int
    landmark_kinds: np.ndarray  # (M,) str
    observer: int
    landmark_ids: np.ndarray  # (M,) int, the log's landmark ids
    last_sensed_steps: np.ndarray  # (N,) int
    objectives: str = "nominal"  # "nominal" (the others' told objectives) | "true" (an oracle's problem)
    road: Road | None = None  # the road description (gtpslam_env.road); None: the straight road of the game
    drivers: str | None = None  # the drivers' model: how they drive their plans; None: not told
    process_noise_std: np.ndarray | None = None  # (3,) the world's per-step process noise σ; None: not told
    planning_dynamics_std: np.ndarray | None = None  # (3,) the dynamics σ the drivers plan with; None: not told
    nominal_starts: np.ndarray | None = None  # (N, 3) the scenario's unperturbed starts; None: not told
    feedback_law: dict | None = None  # the feedback drivers' clip and re-linearisation (FEEDBACK_LAW_KEYS)

    def __post_init__(self) -> None:
        if self.game.speed_channel:
            from gtpslam_env.config import ConfigError

            raise ConfigError(
                f"a Problem whose game has longitudinal={self.game.longitudinal!r} (the speed channel): the "
                "estimators do not model it yet; expected longitudinal='constant'"
            )

    @property
    def n_players(self) -> int:
        return self.game.n_players

    @property
    def observations(self) -> Measurements:
        """Deprecated name of :attr:`measurements` (the sensors' returns, not the RL observation)."""
        import warnings

        warnings.warn(
            "Problem.observations is now Problem.measurements; the old name goes in a later release",
            DeprecationWarning,
            stacklevel=2,
        )
        return self.measurements

    @property
    def horizon(self) -> int:
        return self.game.horizon


def cut_game(game: Game, k: int) -> Game:
    """``game`` over steps ``0 … k`` (:meth:`~gtpslam_env.game.Game.window`: its time-indexed fields cut)."""
    return game.window(0, k)


def cut_problem(problem: Problem, k: int) -> Problem:
    """The problem of the first ``k`` steps of ``problem``: what a batch estimator re-solving
    from scratch at step ``k`` is given (the returns of steps ``0 … k``, the odometry of
    ``u_0 … u_{k−1}``, the game cut to ``k`` steps, the landmarks returned by then,
    re-indexed ``0 … M_k−1`` in ascending log id). Equal to the problem of the episode's log
    cut at step ``k``; ``cut_problem(p, p.horizon)`` is ``p``'s content. :class:`ValueError`
    for a step outside ``0 … problem.horizon``."""
    if not 0 <= k <= problem.horizon:
        raise ValueError(f"cannot cut a problem of {problem.horizon} steps at step {k}")
    obs = problem.measurements
    lm = obs.landmark_returns.select(obs.landmark_returns.step <= k)
    rel = obs.relative_returns.select(obs.relative_returns.step <= k)
    odo = obs.odometry.select(obs.odometry.step < k)
    local = np.unique(lm.landmark)  # the problem's indices of the landmarks returned by step k
    lm = LandmarkReturns(lm.step, lm.observer, np.searchsorted(local, lm.landmark), lm.values, lm.std)
    last = np.full(problem.n_players, -1, dtype=np.int64)
    np.maximum.at(last, rel.target, rel.step)
    last[problem.observer] = min(int(problem.last_sensed_steps[problem.observer]), k)
    return replace(
        problem,
        game=cut_game(problem.game, k),
        measurements=Measurements(lm, rel, odo),
        n_landmarks=int(local.size),
        landmark_kinds=np.asarray(problem.landmark_kinds)[local].copy(),
        landmark_ids=np.asarray(problem.landmark_ids, dtype=np.int64)[local].copy(),
        last_sensed_steps=last,
    )
