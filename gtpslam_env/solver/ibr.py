"""Best responses, iterative best response (IBR) and the joint minimiser of the potential.

A best response minimises one player's objective ``L^i`` (:func:`gtpslam_env.game.player_residuals`)
over its own states, controls and, if it is the landmark observer, the landmarks, with
every other variable held fixed. IBR runs best responses in rounds until, over a whole
round, no part of the state moves more than its tolerance: positions and landmarks
``tol`` [m], headings ``heading_tol`` [rad], controls ``control_tol`` [rad/s] (the
paper's test on the whole state, each part in its own units). The joint method runs one LM on the potential
``p`` over every variable; a minimiser of ``p`` is a Nash equilibrium (the paper's Lemma 1).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import gtsam
import numpy as np

from gtpslam_env import dynamics
from gtpslam_env import game as game_terms
from gtpslam_env.angles import wrap_angle
from gtpslam_env.game import Game, Measurements
from gtpslam_env.solver.factors import LeastSquaresProblem, add_initial_prior, build_problem
from gtpslam_env.solver.lm import LMOptions, LMResult, gtsam_levenberg_marquardt, levenberg_marquardt

DEFAULT_ORDER = (1, 2, 3, 0)  # the paper's order 2, 3, 4, 1 (0-based)
ENGINES = ("python", "gtsam")


def default_order(n_players: int) -> tuple[int, ...]:
    """The non-ego players first, then the ego: ``(1, 2, …, N−1, 0)`` (``DEFAULT_ORDER`` for 4)."""
    return tuple(range(1, n_players)) + (0,)


@dataclass(frozen=True)
class BestResponseRecord:
    """One best response inside IBR: player ``player``'s move in round ``round`` (1-based)."""

    round: int
    player: int
    cost_before: float
    cost_after: float
    potential_after: float
    change: float  # [m], max over steps of the player's position change
    iterations: int
    converged: bool
    heading_change: float = 0.0  # [rad], max over steps
    control_change: float = 0.0  # [rad/s], max over steps
    landmark_change: float = 0.0  # [m], max over the landmarks it moved


@dataclass(frozen=True)
class GameSolution:
    """A solution of the game: trajectories, landmarks and how they were found.

    ``potentials`` holds the potential at the initial guess and after each IBR round
    (for the joint method: at the initial guess and at the result); ``costs`` each
    player's final objective ``L^i``; ``max_change`` the largest trajectory change [m]
    of any player in the last IBR round; ``iterations`` the total LM linearisations.
    """

    states: np.ndarray  # (N, K+1, 3)
    controls: np.ndarray  # (N, K)
    landmarks: np.ndarray | None  # (L, 2)
    method: str  # "ibr" | "potential"
    converged: bool
    rounds: int
    potentials: tuple[float, ...]
    costs: np.ndarray  # (N,)
    iterations: int
    wall_time: float  # [s]
    max_change: float = float("nan")
    history: tuple[BestResponseRecord, ...] = field(default=())

    @property
    def potential(self) -> float:
        """The potential at the solution."""
        return self.potentials[-1]


@dataclass(frozen=True)
class BestResponse:
    """Player ``player``'s best response: the full arrays with its variables replaced."""

    player: int
    states: np.ndarray
    controls: np.ndarray
    landmarks: np.ndarray | None
    cost_before: float
    cost: float
    iterations: int
    converged: bool
    change: float  # [m], max over steps of the player's position change
    heading_change: float = 0.0  # [rad], max over steps of the player's heading change
    control_change: float = 0.0  # [rad/s], max over steps of the player's control change
    landmark_change: float = 0.0  # [m], max over landmarks of the position change


def dead_reckoning(game: Game) -> tuple[np.ndarray, np.ndarray]:
    """Each player's rollout of zero controls (on a curved road: its lane-keeping yaw rates
    ``game.control_ref``) from its initial state: ``(N, K+1, 3)``, ``(N, K)``. With the speed channel
    the controls are ``(N, K, 2)``, each driver holding its current speed ``game.initial_speed``."""
    if game.speed_channel:
        yaw = np.array(game.control_ref, dtype=float) if game.curved else np.zeros((game.n_players, game.horizon))
        controls = np.stack([yaw, np.broadcast_to(game.initial_speed[:, None], yaw.shape)], axis=-1)
        return dynamics.rollout_controls(game.initial_states, controls, None, game.dt, game.longitudinal), controls
    if game.curved:
        controls = np.array(game.control_ref, dtype=float)
        return dynamics.rollout(game.initial_states, controls, game.speed, game.dt), controls
    controls = np.zeros((game.n_players, game.horizon))
    return dynamics.rollout(game.initial_states, controls, game.speed, game.dt), controls


def trajectory_change(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """Per player, the largest position change [m] over the steps: ``(..., K+1, 3)`` → ``(...)``."""
    d = np.hypot(new[..., 0] - old[..., 0], new[..., 1] - old[..., 1])
    return d.max(axis=-1)


def _check_measurements(measurements: Measurements | None, landmarks: np.ndarray | None) -> None:
    if measurements is None:
        return
    lm = measurements.landmark_returns
    if len(lm) == 0:
        return
    if landmarks is None:
        raise ValueError("measurements contain landmark returns: pass `landmarks`, an initial guess (L, 2)")
    observers = np.unique(lm.observer)
    if observers.size > 1:
        raise ValueError(
            f"landmark returns from several observers {observers.tolist()}: the map must have one owner "
            "(the ego) for the game to stay a potential game"
        )
    if lm.landmark.size and lm.landmark.max() >= len(landmarks):
        raise ValueError(f"landmark returns refer to landmark {lm.landmark.max()}, but landmarks has {len(landmarks)}")


def initial_arrays(
    game: Game, initial: Any = None, landmarks: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The starting arrays from ``initial``: None (dead reckoning), a :class:`GameSolution`,
    a mapping with ``states``/``controls`` (and ``landmarks``), or a tuple
    ``(states, controls[, landmarks])``. Fixed initial states are reset to the game's.
    ``landmarks``, if given, overrides the initial guess's.
    """
    guess_landmarks = None
    if initial is None:
        states, controls = dead_reckoning(game)
    elif isinstance(initial, (GameSolution, BestResponse)):
        states, controls, guess_landmarks = initial.states, initial.controls, initial.landmarks
    elif isinstance(initial, Mapping):
        states, controls = initial["states"], initial["controls"]
        guess_landmarks = initial.get("landmarks")
    elif isinstance(initial, Sequence) and len(initial) in (2, 3):
        states, controls = initial[0], initial[1]
        guess_landmarks = initial[2] if len(initial) == 3 else None
    else:
        raise TypeError(
            "initial must be None, a GameSolution, a mapping or (states, controls[, landmarks]), "
            f"got {type(initial).__name__}"
        )
    n, k = game.n_players, game.horizon
    states = np.array(states, dtype=float)
    controls = np.array(controls, dtype=float)
    if states.shape != (n, k + 1, 3) or controls.shape != game.controls_shape():
        raise ValueError(
            f"initial states {states.shape} / controls {controls.shape}: expected {(n, k + 1, 3)} / "
            f"{game.controls_shape()} (longitudinal={game.longitudinal!r})"
        )
    for i in range(n):
        if game.fixed_initial(i):
            states[i, 0] = game.initial_states[i]
    lms = landmarks if landmarks is not None else guess_landmarks
    lms = None if lms is None else np.array(lms, dtype=float)
    if lms is not None and (lms.ndim != 2 or lms.shape[1] != 2):
        raise ValueError(f"landmarks must be (L, 2), got {lms.shape}")
    return states, controls, lms


def _minimise(problem, lm_options: LMOptions | None, engine: str) -> LMResult:
    if engine == "python":
        return levenberg_marquardt(problem, lm_options)
    if engine == "gtsam":
        return gtsam_levenberg_marquardt(problem, lm_options)
    raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")


def best_response(
    i: int,
    game: Game,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    *,
    lm_options: LMOptions | None = None,
    engine: str = "python",
) -> BestResponse:
    """Player ``i``'s best response to the others' current trajectories.

    Minimises ``L^i`` over player ``i``'s states (``x_0`` only if not fixed), controls
    and, when ``measurements`` hold its landmark returns, the landmarks it observes,
    starting from the given arrays. ``engine="gtsam"`` uses GTSAM's stock C++ LM on the
    same factor graph (slow with custom factors; for comparison).
    """
    states = np.asarray(states, dtype=float)
    problem = build_problem(game, i, states, controls, landmarks, measurements)
    return _respond(i, problem, states, controls, landmarks, lm_options, engine)


def _respond(
    i: int,
    problem: LeastSquaresProblem,
    states: np.ndarray,
    controls: np.ndarray,
    landmarks: np.ndarray | None,
    lm_options: LMOptions | None,
    engine: str,
) -> BestResponse:
    """Player ``i``'s best response on ``problem``, its best-response problem at these arrays."""
    result = _minimise(problem, lm_options, engine)
    new_states, new_controls, new_landmarks = result.arrays
    return BestResponse(
        player=i,
        states=new_states,
        controls=new_controls,
        landmarks=new_landmarks,
        cost_before=result.initial_cost,
        cost=result.cost,
        iterations=result.iterations,
        converged=result.converged,
        change=float(trajectory_change(states[i], new_states[i])),
        heading_change=float(np.max(np.abs(wrap_angle(new_states[i, :, 2] - states[i, :, 2])))),
        control_change=float(np.max(np.abs(new_controls[i] - np.asarray(controls)[i]), initial=0.0)),
        landmark_change=_landmark_change(landmarks, new_landmarks),
    )


class BestResponseProblems:
    """Each player's best-response problem of one game (and measurements), built once and rebased to
    the latest arrays for every later response (:meth:`LeastSquaresProblem.rebase`): in IBR only the
    other players' trajectories (constants of the interaction terms) and the initial guess change
    between a player's responses, not its graph. ``problems(i, states, controls, landmarks)`` is
    ``build_problem(game, i, states, controls, landmarks, measurements)``'s problem, bit for bit, with
    the elimination ordering (COLAMD) computed once too. A problem whose native factors hold constants
    (inter-vehicle returns of a target held fixed, when ``measurements`` has them) is built anew each time.
    """

    def __init__(self, game: Game, measurements: Measurements | None = None) -> None:
        self.game = game
        self.measurements = measurements
        self._problems: dict[int, LeastSquaresProblem] = {}
        self.builds = 0  # how many problems were built

    def __call__(
        self, i: int, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None
    ) -> LeastSquaresProblem:
        problem = self._problems.get(i)
        if problem is not None and (problem.base[2] is None) == (landmarks is None):
            problem.rebase(states, controls, landmarks)
            return problem
        problem = build_problem(self.game, i, states, controls, landmarks, self.measurements)
        self.builds += 1
        if problem.rebasable:
            problem.ordering = problem.graph.orderingCOLAMD()  # what the LM computes otherwise, every time
            self._problems[i] = problem
        return problem


def _landmark_change(old: np.ndarray | None, new: np.ndarray | None) -> float:
    if old is None or new is None or len(old) == 0:
        return 0.0
    return float(np.max(np.hypot(*(np.asarray(new) - np.asarray(old)).T)))


def _player_costs(game, states, controls, landmarks, measurements) -> np.ndarray:
    return np.array(
        [
            game_terms.player_cost_value(i, states, controls, game, landmarks=landmarks, measurements=measurements)
            for i in range(game.n_players)
        ]
    )


def solve_ibr(
    game: Game,
    *,
    initial: Any = None,
    order: Sequence[int] | None = None,
    tol: float = 1e-3,
    max_rounds: int = 50,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    lm_options: LMOptions | None = None,
    engine: str = "python",
    heading_tol: float = 1e-4,
    control_tol: float = 1e-3,
) -> GameSolution:
    """Iterative best response (the paper's Algorithm 1).

    Rounds over the players in ``order`` (0-based; default :func:`default_order`, for four
    players ``(1, 2, 3, 0)``, the paper's 2, 3, 4, 1), each best-responding to the others'
    latest trajectories, until over a whole round the whole state has stopped moving (then
    ``converged``): every position and landmark by less than ``tol`` [m], every heading by
    less than ``heading_tol`` [rad] and every control by less than ``control_tol`` [rad/s]
    (defaults 1 mm, 1e-4 rad, 1e-3 rad/s: a heading change of 1e-4 rad moves the next
    position by 0.6 mm at 6 m per step); or ``max_rounds`` rounds have run.
    ``initial``: see :func:`initial_arrays` (default: dead reckoning). ``landmarks``: initial guess of the
    landmark positions ``(L, 2)`` for the estimation game; with ``measurements`` None the
    problem is the pure driving game. ``engine="gtsam"`` solves each best response with
    GTSAM's stock LM (for comparison). Never raises for non-convergence. Each player's
    best-response graph is built once and rebased to the others' latest trajectories before each
    of its responses (:class:`BestResponseProblems`): the same responses as building them anew.
    """
    start = time.perf_counter()
    n = game.n_players
    order = default_order(n) if order is None else tuple(int(i) for i in order)
    if not (tol > 0 and heading_tol > 0 and control_tol > 0):
        raise ValueError(f"tol, heading_tol and control_tol must be > 0, got {tol}, {heading_tol}, {control_tol}")
    if sorted(order) != list(range(n)):
        raise ValueError(f"order must be a permutation of the players 0..{n - 1}, got {order}")
    states, controls, lms = initial_arrays(game, initial, landmarks)
    _check_measurements(measurements, lms)
    pot = game_terms.potential_value(states, controls, game, landmarks=lms, measurements=measurements)
    potentials = [pot]
    history: list[BestResponseRecord] = []
    iterations = 0
    converged = False
    rounds = 0
    max_change = float("nan")
    problems = BestResponseProblems(game, measurements)
    for q in range(1, max_rounds + 1):
        rounds = q
        max_change = 0.0
        others = 0.0  # the largest heading/control/landmark change relative to its tolerance
        for i in order:
            br = _respond(i, problems(i, states, controls, lms), states, controls, lms, lm_options, engine)
            states, controls, lms = br.states, br.controls, br.landmarks
            pot = game_terms.potential_value(states, controls, game, landmarks=lms, measurements=measurements)
            iterations += br.iterations
            max_change = max(max_change, br.change)
            others = max(others, br.heading_change / heading_tol, br.control_change / control_tol)
            others = max(others, br.landmark_change / tol)
            history.append(
                BestResponseRecord(
                    q,
                    i,
                    br.cost_before,
                    br.cost,
                    pot,
                    br.change,
                    br.iterations,
                    br.converged,
                    br.heading_change,
                    br.control_change,
                    br.landmark_change,
                )
            )
        potentials.append(pot)
        if max_change < tol and others < 1.0:
            converged = True
            break
    return GameSolution(
        states=states,
        controls=controls,
        landmarks=lms,
        method="ibr",
        converged=converged,
        rounds=rounds,
        potentials=tuple(potentials),
        costs=_player_costs(game, states, controls, lms, measurements),
        iterations=iterations,
        wall_time=time.perf_counter() - start,
        max_change=max_change,
        history=tuple(history),
    )


def solve_potential(
    game: Game,
    *,
    initial: Any = None,
    landmarks: np.ndarray | None = None,
    measurements: Measurements | None = None,
    lm_options: LMOptions | None = None,
    engine: str = "python",
) -> GameSolution:
    """One joint LM on the potential ``p`` over every player's variables (and the landmarks).

    A minimiser of ``p`` is an open-loop Nash equilibrium of the game; the result can
    seed :func:`solve_ibr` (``initial=solution``). Arguments as in :func:`solve_ibr`.
    """
    start = time.perf_counter()
    states, controls, lms = initial_arrays(game, initial, landmarks)
    _check_measurements(measurements, lms)
    problem = build_problem(game, None, states, controls, lms, measurements)
    return _joint_solution(game, problem, measurements, _minimise(problem, lm_options, engine), start)


def _joint_solution(game, problem, measurements, result: LMResult, start: float) -> GameSolution:
    states, controls, lms = result.arrays
    return GameSolution(
        states=states,
        controls=controls,
        landmarks=lms,
        method="potential",
        converged=result.converged,
        rounds=0,
        potentials=(result.initial_cost, result.cost),
        costs=_player_costs(game, states, controls, lms, measurements),
        iterations=result.iterations,
        wall_time=time.perf_counter() - start,
    )


def start_prior_graph(game: Game) -> gtsam.NonlinearFactorGraph:
    """The prior factors of ``game``'s uncertain starts."""
    graph = gtsam.NonlinearFactorGraph()
    for i in range(game.n_players):
        if not game.fixed_initial(i):
            add_initial_prior(graph, i, game)
    return graph


def same_but_start_means(a: Game, b: Game) -> bool:
    """Whether games ``a`` and ``b`` differ at most in their uncertain starts' prior means
    (everything else equal, the same starts known and at the same states)."""
    for f in fields(Game):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        if f.name == "initial_states":
            continue
        if va is not vb and not np.array_equal(va, vb):
            return False
    fixed = np.all(np.asarray(a.initial_std) == 0.0, axis=1)
    return bool(np.array_equal(np.asarray(a.initial_states)[fixed], np.asarray(b.initial_states)[fixed]))


class PotentialSolver:
    """:func:`solve_potential` (Python LM) for a sequence of games that differ only in their
    uncertain starts' prior means, as the start fixed point solves them
    (:mod:`gtpslam_env.solver.starts`): the factor graphs of the drivers' terms and of the
    measurements and their elimination ordering are built once; only the start prior factors
    are made anew for each game. ``solver(game, initial)`` with ``initial`` as in
    :func:`initial_arrays` (a tuple ``(states, controls, landmarks)``); a game of another
    structure rebuilds the graphs. The result is :func:`solve_potential`'s.
    """

    def __init__(self, measurements: Measurements | None = None, lm_options: LMOptions | None = None) -> None:
        self.measurements = measurements
        self.lm_options = lm_options
        # (game, landmarks given, drivers' part, measurement part, joint graph, ordering)
        self._core: tuple | None = None
        self.builds = 0  # how many times the graphs were built

    def _parts(self, game: Game, states, controls, landmarks):
        core = self._core
        if core is None or core[1] != (landmarks is not None) or not same_but_start_means(core[0], game):
            drivers = build_problem(game, None, states, controls, None, None, start_priors=False)
            measured = build_problem(
                game, None, states, controls, landmarks, self.measurements, start_priors=False, driver_terms=False
            )
            graph = gtsam.NonlinearFactorGraph()
            graph.push_back(drivers.graph)
            graph.push_back(measured.graph)
            core = self._core = (game, landmarks is not None, drivers, measured, graph, graph.orderingCOLAMD())
            self.builds += 1
        return core

    def problem(
        self, game: Game, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None
    ) -> LeastSquaresProblem:
        """The joint potential problem of ``game`` at these arrays (as :func:`build_problem` builds it)."""
        _, _, drivers, measured, shared, ordering = self._parts(game, states, controls, landmarks)
        graph = gtsam.NonlinearFactorGraph()
        graph.push_back(shared)
        graph.push_back(start_prior_graph(game))
        base = (np.array(states, dtype=float), np.array(controls, dtype=float), None)
        if landmarks is not None:
            base = (base[0], base[1], np.array(landmarks, dtype=float))
        return LeastSquaresProblem(
            graph, measured.layout, drivers.terms + measured.terms, base, self.cost_of(game), ordering
        )

    def cost_of(self, game: Game):
        """The potential of ``game`` with these measurements, as a function of the full arrays."""
        measurements = self.measurements

        def cost(s, u, lms):
            return game_terms.potential_value(s, u, game, landmarks=lms, measurements=measurements)

        return cost

    def parts(
        self, game: Game, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None
    ) -> tuple[LeastSquaresProblem, LeastSquaresProblem]:
        """The drivers' terms (no start priors) and the measurements of ``game``'s joint problem."""
        core = self._parts(game, states, controls, landmarks)
        return core[2], core[3]

    def linearize_parts(
        self, game: Game, states: np.ndarray, controls: np.ndarray, landmarks: np.ndarray | None
    ) -> tuple[gtsam.GaussianFactorGraph, gtsam.GaussianFactorGraph, LeastSquaresProblem]:
        """The drivers' terms (no start priors) and the measurements, each linearised at these
        arrays, and the problem whose variables they are on."""
        problem = self.problem(game, states, controls, landmarks)
        _, _, drivers, measured, _, _ = self._core
        values = problem.initial_values()
        problem.prime(*problem.base)
        try:
            return drivers.graph.linearize(values), measured.graph.linearize(values), problem
        finally:
            problem.unprime()

    def __call__(self, game: Game, initial: Any) -> GameSolution:
        start = time.perf_counter()
        landmarks = initial[2] if isinstance(initial, Sequence) and len(initial) == 3 else None
        states, controls, lms = initial_arrays(game, initial, landmarks)
        _check_measurements(self.measurements, lms)
        problem = self.problem(game, states, controls, lms)
        return _joint_solution(game, problem, self.measurements, levenberg_marquardt(problem, self.lm_options), start)
