"""Nash-equilibrium drivers: the built-in opponents and the source of every benchmark episode.

The drivers play a local open-loop Nash equilibrium of the highway game, found by
iterative best response in :mod:`gtpslam_env.solver` (the same solver GTP-SLAM uses).
The vehicles of an episode share one solve (:class:`NashPlan`); each :class:`NashAgent`
reads its own yaw rates from it. :class:`RecedingHorizonNash` re-solves from the current
states every ``replan_every`` steps, for opponents that react to a learning agent.
"""

from __future__ import annotations

import hashlib
import weakref
from collections import OrderedDict
from dataclasses import fields, replace
from typing import Any

import numpy as np

from gtpslam_env import dynamics, sensors
from gtpslam_env.config import validate_config
from gtpslam_env.dynamics import rollout
from gtpslam_env.game import Game
from gtpslam_env.observation import physical
from gtpslam_env.scenario import Scenario, make_scenario
from gtpslam_env.solver import GameSolution, solve_ibr, solve_potential

METHODS = ("ibr", "potential")


def solve_equilibrium(
    game: Game | None = None,
    *,
    initial_states: np.ndarray | None = None,
    config: dict[str, Any] | None = None,
    seed: int | None = 0,
    method: str = "ibr",
    **solver_options: Any,
) -> GameSolution:
    """The open-loop Nash equilibrium of the driving game (no measurement terms).

    ``game``: the players' objectives and initial states (default: the true game of the
    scenario made from ``config`` and ``seed``, i.e. with no arguments the default
    scenario); ``initial_states`` ``(N, 3)`` replaces the game's. ``method``: ``"ibr"``
    (iterative best response, the paper's) or ``"potential"`` (one joint LM on the
    potential; its minimiser is an equilibrium too). ``solver_options`` go to
    :func:`gtpslam_env.solver.solve_ibr` / :func:`~gtpslam_env.solver.solve_potential`.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if game is None:
        game = make_scenario(validate_config(config), seed).true_game
    elif config is not None:
        raise ValueError("pass either a game or a config, not both")
    if initial_states is not None:
        initial_states = np.asarray(initial_states, dtype=float)
        if initial_states.shape != (game.n_players, 3) or not np.all(np.isfinite(initial_states)):
            raise ValueError(
                f"initial_states must be finite with shape {(game.n_players, 3)}, got {initial_states.shape}"
            )
        game = replace(game, initial_states=initial_states, initial_std=np.zeros((game.n_players, 3)))
    if game.speed_channel:
        return speed_channel_equilibrium(game, **solver_options)
    solve = solve_ibr if method == "ibr" else solve_potential
    return solve(game, **solver_options)


SPEED_CHANNEL_LM_ITERATIONS = 300  # the joint LM needs 100-200 iterations with the speed channel (scenarios.md)


_SPEED_CHANNEL_CACHE: OrderedDict[str, GameSolution] = OrderedDict()
SPEED_CHANNEL_CACHE_SIZE = 16


def _game_digest(game: Game, extra: tuple) -> str:
    """A digest of every field of ``game`` (arrays by content) and ``extra``."""
    h = hashlib.sha1(repr(extra).encode())
    for f in fields(game):
        value = getattr(game, f.name)
        if isinstance(value, np.ndarray):
            h.update(f.name.encode() + repr(value.shape).encode() + np.ascontiguousarray(value, dtype=float).tobytes())
        else:
            h.update(f"{f.name}={value!r}".encode())
    return h.hexdigest()


def speed_channel_equilibrium(game: Game, *, seed: int = 0, max_restarts: int = 5) -> GameSolution:
    """:func:`_speed_channel_equilibrium`, cached by the game's content (the last 16): its solves take minutes,
    and the episodes of one seed (the replay of each aggressive ego, say) share their game."""
    key = _game_digest(game, (seed, max_restarts))
    solution = _SPEED_CHANNEL_CACHE.get(key)
    if solution is None:
        solution = _SPEED_CHANNEL_CACHE[key] = _speed_channel_equilibrium(game, seed=seed, max_restarts=max_restarts)
        while len(_SPEED_CHANNEL_CACHE) > SPEED_CHANNEL_CACHE_SIZE:
            _SPEED_CHANNEL_CACHE.popitem(last=False)
    _SPEED_CHANNEL_CACHE.move_to_end(key)
    return solution


def _speed_channel_equilibrium(game: Game, *, seed: int = 0, max_restarts: int = 5) -> GameSolution:
    """The open-loop equilibrium of a game with the speed channel by :func:`gtpslam_env.solver.solve_nash` (the
    joint minimiser of the potential, checked by :func:`~gtpslam_env.solver.nash_gap` and restarted from the best
    unilateral deviation while one pays), with ``LMOptions(max_iterations=300)``, from dead reckoning and, if that
    one fails the check, again from the constant-speed game's equilibrium with every driver at its preferred speed
    (starts matter: ``docs/environments/scenarios.md``). Of the two, one that passes the check, else the one of
    lower potential with ``converged=False``."""
    from gtpslam_env.solver import LMOptions, solve_nash

    options = LMOptions(max_iterations=SPEED_CHANNEL_LM_ITERATIONS)
    found = [solve_nash(game, max_restarts=max_restarts, lm_options=options, seed=seed)]
    if not found[0].gap.passed:
        constant = solve_ibr(replace(game, longitudinal="constant", initial_speed=None))
        preferred = np.broadcast_to(game.speed[:, None], constant.controls.shape)
        controls = np.stack([constant.controls, preferred], axis=-1)
        states = dynamics.rollout_controls(game.initial_states, controls, game.speed, game.dt, "acceleration")
        found.append(
            solve_nash(game, initial=(states, controls), max_restarts=max_restarts, lm_options=options, seed=seed)
        )
    best = min(found, key=lambda r: (not r.gap.passed, r.potentials[-1]))
    return replace(best.solution, converged=bool(best.gap.passed))


class NashPlan:
    """One equilibrium solve shared by all the vehicles of an episode."""

    def __init__(self, game: Game, method: str = "ibr", **solver_options: Any) -> None:
        self.game = game
        self.solution = solve_equilibrium(game, method=method, **solver_options)

    def control(self, player: int, step: int) -> float:
        """Player ``player``'s planned yaw rate at ``step`` (0 past the plan's horizon)."""
        controls = self.solution.controls
        return float(controls[player, step]) if step < controls.shape[1] else 0.0

    def controls(self, step: int) -> np.ndarray:
        """Every player's planned yaw rate at ``step``, ``(N,)``."""
        return np.array([self.control(i, step) for i in range(self.game.n_players)])


def shared_plan(scenario: Scenario, method: str = "ibr", **solver_options: Any) -> NashPlan:
    """The equilibrium of ``scenario``'s true game, solved once and shared by its agents."""
    key = (id(scenario), method, tuple(sorted(solver_options.items())))
    entry = _PLANS.get(key)
    if entry is not None and entry[0]() is scenario:
        return entry[1]
    plan = NashPlan(scenario.true_game, method=method, **solver_options)
    for stale in [k for k, (ref, _) in _PLANS.items() if ref() is None]:
        del _PLANS[stale]
    _PLANS[key] = (weakref.ref(scenario), plan)
    return plan


_PLANS: dict[tuple, tuple[weakref.ref, NashPlan]] = {}


class NashBatch:
    """The ``"open-loop"`` (open-loop) opponents of ``B`` worlds at once: each world's
    :func:`shared_plan` (solved at its reset, as :class:`NashAgent` does), read at every world's
    step in one array call; float32 actions. Options as :class:`NashAgent`'s."""

    def __init__(self, config: dict[str, Any], num_worlds: int, method: str = "ibr", **solver_options: Any) -> None:
        from gtpslam_env.config import horizon

        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.method = method
        self.solver_options = solver_options
        self.horizon = horizon(config)
        # the speed channel: each step's planned (yaw rate, acceleration), the world's action
        self.speed_channel = config.get("longitudinal", "constant") == "acceleration"
        extra = (2,) if self.speed_channel else ()
        self.controls = np.zeros((int(num_worlds), len(config["start_lanes"]), self.horizon + 1, *extra))

    def start(self, world: int, scenario: Scenario) -> None:
        """World ``world`` starts an episode of ``scenario``: its plan (the last column stays 0: past the plan)."""
        plan = shared_plan(scenario, self.method, **self.solver_options)
        controls = plan.solution.controls
        if self.speed_channel:  # the plan's speeds as the accelerations between them, from the initial speeds
            g = plan.game
            speeds = controls[..., 1]
            before = np.concatenate([g.initial_speed[:, None], speeds[:, :-1]], axis=1)
            controls = np.stack([controls[..., 0], dynamics.acceleration_of(before, speeds, g.dt)], axis=-1)
        self.controls[world, :, : controls.shape[1]] = controls

    def actions(self, steps: np.ndarray, states: np.ndarray, stepped: np.ndarray) -> np.ndarray:
        """Every vehicle's planned yaw rate ``(B, N)`` float32 at steps ``(B,)`` (the speed channel: the planned
        (yaw rate, acceleration) ``(B, N, 2)``)."""
        k = np.minimum(steps, self.horizon)
        return self.controls[np.arange(k.size), :, k].astype(np.float32)


class NashAgent:
    """Plays vehicle ``agent_index``'s share of the open-loop Nash equilibrium.

    Built as an opponent policy (``config["opponent"] = "open-loop"``):
    ``NashAgent(scenario, agent_index, method="ibr", **solver_options)``; the vehicles of
    one scenario share one solve. Called once per step, ``agent(observation)`` returns
    the planned yaw rate at that step as a ``(1,)`` array (``agent(observation, step)``
    names the step explicitly). Open loop: the observation is
    not used, so with process noise on the realised trajectory departs from the plan,
    as it should. Pass a :class:`NashPlan` instead of a scenario to share a plan
    explicitly.
    """

    def __init__(self, scenario: Scenario | NashPlan, agent_index: int, method: str = "ibr", **solver_options: Any):
        plan = scenario if isinstance(scenario, NashPlan) else shared_plan(scenario, method, **solver_options)
        if not 0 <= agent_index < plan.game.n_players:
            raise ValueError(f"agent_index {agent_index} is not a player of the plan (0..{plan.game.n_players - 1})")
        self.plan = plan
        self.agent_index = agent_index
        self.step = 0

    def __call__(self, observation: Any = None, step: int | None = None) -> np.ndarray:
        if step is not None:
            self.step = int(step)
        action = np.array([self.plan.control(self.agent_index, self.step)], dtype=np.float32)
        self.step += 1
        return action

    act = __call__

    def reset(self) -> None:
        """Start again from step 0 (a new episode of the same scenario)."""
        self.step = 0


class RecedingHorizonNash:
    """Re-solves the equilibrium from the current states every ``replan_every`` steps.

    ``controls(step, states)`` takes every vehicle's current state ``(N, 3)``; at a replan
    step it solves the game from there over the next ``horizon`` steps (``None``: to the end
    of the stretch), warm-started from the previous plan shifted to the new start (padded
    with straight driving), and returns the new plan's first yaw rates.
    """

    def __init__(
        self,
        game: Game,
        replan_every: int = 10,
        method: str = "ibr",
        horizon: int | None = None,
        **solver_options: Any,
    ) -> None:
        if isinstance(replan_every, bool) or not isinstance(replan_every, int) or replan_every < 1:
            raise ValueError(f"replan_every must be an integer >= 1, got {replan_every!r}")
        if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
            raise ValueError(f"horizon must be None or an integer >= 1 [steps], got {horizon!r}")
        if horizon is not None and horizon < replan_every:
            raise ValueError(f"horizon {horizon} must be at least replan_every {replan_every}")
        self.game = game
        self.horizon = horizon
        self.replan_every = replan_every
        self.method = method
        self.solver_options = solver_options
        self._plan: GameSolution | None = None
        self._plan_start = 0
        self.solves = 0

    @property
    def plan(self) -> GameSolution | None:
        """The current plan (``None`` before the first call)."""
        return self._plan

    @property
    def plan_start(self) -> int:
        """The step the current plan starts at."""
        return self._plan_start

    def controls(self, step: int, states: np.ndarray) -> np.ndarray:
        if step >= self.game.horizon:
            return np.zeros(self.game.n_players)
        if self._plan is None or step - self._plan_start >= self.replan_every:
            self._replan(step, np.asarray(states, dtype=float))
        return self._plan.controls[:, step - self._plan_start].copy()

    def _replan(self, step: int, states: np.ndarray) -> None:
        end = self.game.horizon if self.horizon is None else min(step + self.horizon, self.game.horizon)
        sub = replace(
            self.game.window(step, end),
            initial_states=states.copy(),
            initial_std=np.zeros_like(states),
        )
        initial = None
        if self._plan is not None:  # warm start: the rest of the previous plan, padded straight
            offset = step - self._plan_start
            old_u = self._plan.controls[:, offset : offset + sub.horizon]
            pad = sub.horizon - old_u.shape[1]
            u = np.concatenate([old_u, np.zeros((sub.n_players, pad))], axis=1)
            initial = (rollout(states, u, sub.speed, sub.dt), u)
        self._plan = solve_equilibrium(sub, method=self.method, initial=initial, **self.solver_options)
        self._plan_start = step
        self.solves += 1


class RecedingHorizonNashAgent:
    """A Nash opponent that re-solves the equilibrium every ``replan_every`` steps from
    what it sees, so it reacts to a learning ego (``config["opponent"] =
    "receding"``, ``config["opponent_options"] = {"replan_every": 10, "horizon": 30}``).

    Each driver plans for itself: at a replan step it solves the game over the next
    ``horizon`` steps (default 30, 6 s; ``None``: to the end of the stretch) from its own
    state and its inter-vehicle returns (the others' positions in its frame, turned into
    world positions; their headings as its previous plan predicted them), warm-started from
    its previous plan shifted to the new start, and plays its own part of that equilibrium
    until the next replan.

    Cost: one GTSAM equilibrium solve per opponent per replan. Measured on this project's
    2-core machine, Gymnasium env, lane-keeping ego, seeds 0-1 (``python -m gtpslam_env speed
    env`` prints the first row): defaults (horizon 30, IBR, replan every 10 steps) about 6 s
    per 166-step episode; ``"method": "potential"`` about 3.2 s; ``"horizon": None`` (the
    whole remaining stretch) about 17 s. For fast reactive opponents use ``"feedback"``
    (:class:`agents.feedback.NashFeedbackAgent`, thousands of steps per second).
    """

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int,
        replan_every: int = 10,
        method: str = "ibr",
        horizon: int | None = 30,
        **solver_options: Any,
    ) -> None:
        if not 0 <= agent_index < scenario.n_vehicles:
            raise ValueError(
                f"agent_index {agent_index} is not a vehicle of the scenario (0..{scenario.n_vehicles - 1})"
            )
        self.planner = RecedingHorizonNash(
            scenario.true_game, replan_every=replan_every, method=method, horizon=horizon, **solver_options
        )
        self.agent_index = agent_index
        self.n = scenario.n_vehicles
        self.step = 0
        self._guess = scenario.nominal_initial_states.copy()
        self._config = scenario.config

    def __call__(self, observation: Any, step: int | None = None) -> np.ndarray:
        if step is not None:
            self.step = int(step)
        states = self._states_seen(observation)
        action = self.planner.controls(self.step, states)[self.agent_index]
        self.step += 1
        return np.array([action], dtype=np.float32)

    act = __call__

    def _states_seen(self, observation: Any) -> np.ndarray:
        plan = self.planner.plan
        if plan is not None:
            offset = min(self.step - self.planner.plan_start, plan.states.shape[1] - 1)
            states = plan.states[:, offset].copy()
        else:
            states = self._guess.copy()
        observation = physical(observation, self._config)
        own = np.asarray(observation["state"], dtype=float)
        states[self.agent_index] = own
        others = np.array([j for j in range(self.n) if j != self.agent_index])
        seen = np.asarray(observation["vehicles_mask"], dtype=bool)
        states[others[seen], :2] = sensors.position_from_relative(own, np.asarray(observation["vehicles"])[seen])
        return states
