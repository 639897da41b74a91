"""A game-theoretic planner for the ego: a receding-horizon Nash game solved from what it observes.

:class:`NashPlannerAgent` (the built-in ego policy ``"nash-planner"`` of ``gtpslam evaluate``)
drives one vehicle, by default the ego ``vehicle_0``. Every ``replan_every`` steps, and whenever
what it observes has departed from its plan by more than ``replan_distance`` metres, it solves the
driving game over the next ``horizon`` steps from the states it reads in its observation, with the
one equilibrium solver of the package (:func:`agents.nash.solve_equilibrium`: iterative best
response on the GTSAM factor graphs, warm-started from the rest of its previous plan, as
:class:`agents.nash.RecedingHorizonNash` does for the opponents), and plays its own share of that
equilibrium until the next solve.

The game is local: the planner's vehicle and the ``players − 1`` nearest others within
``radius`` metres of it (the others cannot reach it within a short horizon); a vehicle outside the
game is predicted to drive straight on. The solve's cost grows quickly with the players (cold, on
this project's loaded 2-core machine: 8 players over 25 steps 1.3 s, 4 players over 15 steps 0.4 s),
so the local game keeps the planner usable in the 8- and 16-vehicle scenarios.

What it reads (:func:`gtpslam_env.observation.physical` undoes the observation's normalisation and
the flat layout with the scenario's documented constants):

- its own state ``(px, py, θ)``: the observation's ``"state"``;
- every other vehicle's position: the observation's ``"vehicles"`` entry (its position in the
  planner's frame) turned into a world position (:func:`gtpslam_env.sensors.position_from_relative`).
  On the truth (``ego_observation="true"``) only the slots of ``vehicles_mask`` hold a return; an
  unsensed vehicle keeps the position its last plan predicted. On a belief
  (``ego_observation="estimate"`` with an online estimator) every slot holds the estimate, used
  for all;
- the others' headings, which no observation shows: the headings it predicted for this step (its
  plan's for the players of its game, straight driving for the others; at the first step the
  scenario's nominal starts).

So on the truth it plans from noisy returns (σ = ``noise_std``), and on a belief from the online
estimator's estimate: the difference of its scores is what the estimate costs (or buys) a planner.

The game it solves is the one an estimator is told (``scenario.nominal_game``: the drivers'
nominal objectives and lane plans, no hidden driver variation), with the drivers' own dynamics
weight (``true_game.sigma_dynamics``; the told game widens it by the process noise, which suits an
estimator but would let a planner bend its kinematics). Its yaw rates are clipped to
``max_yaw_rate``.

Speed. One IBR solve of the local game over ``horizon`` steps per re-plan; :attr:`timing` (and
:meth:`NashPlannerAgent.stats`) counts the solves and the seconds spent planning. The defaults
(``horizon=20`` steps = 4 s, ``replan_every=5`` steps = 1 s, ``replan_distance=1.0`` m,
``players=4``, ``radius=80`` m) were chosen for a 100-episode evaluation in minutes rather than
hours; ``docs/tasks.md`` gives the measured planning time per step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agents.nash import METHODS, solve_equilibrium
from gtpslam_env import sensors
from gtpslam_env.dynamics import rollout
from gtpslam_env.observation import physical
from gtpslam_env.scenario import Scenario


@dataclass(frozen=True)
class PlannerTiming:
    """How often a planner solved and how long it took (wall clock, one episode or more)."""

    steps: int  # steps it acted at
    solves: int  # equilibrium solves (periodic and forced)
    forced: int  # of which forced by a departure from the plan
    seconds: float  # wall clock spent in the solves
    cpu_seconds: float = 0.0  # CPU time of this process spent in the solves (the load-independent figure)

    @property
    def seconds_per_step(self) -> float:
        return self.seconds / self.steps if self.steps else 0.0

    @property
    def cpu_seconds_per_step(self) -> float:
        return self.cpu_seconds / self.steps if self.steps else 0.0


class NashPlannerAgent:
    """The receding-horizon game-theoretic planner (see the module docstring).

    Built like every driver of the opponent protocol (:mod:`gtpslam_env.opponents`):
    ``NashPlannerAgent(scenario, agent_index=0, **options)`` once per episode, then called
    ``agent(observation, step)`` (or ``agent.act(...)``) once per step with the observation (dict or
    flat, normalised or not, as the scenario's config has it); returns the yaw rate ``(1,)`` float32.

    Args:
        scenario: the episode's :class:`~gtpslam_env.scenario.Scenario`.
        agent_index: the vehicle it drives (default 0, the ego).
        horizon: steps of each solved game (default 20, 4 s at 5 Hz; shorter near the end).
        replan_every: steps between periodic solves (default 5).
        replan_distance: [m] re-plan early when a vehicle of the game is observed farther than
            this from where the current plan put it (``None``: only periodic solves).
        players: vehicles in the solved game, its own included (default 4).
        radius: [m] only vehicles this close are in the game (default 80).
        method: ``"ibr"`` (the paper's) or ``"potential"``; ``solver_options`` go to the solver
            (:func:`agents.nash.solve_equilibrium`).
    """

    uses_world_state = False

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int = 0,
        *,
        horizon: int = 20,
        replan_every: int = 5,
        replan_distance: float | None = 1.0,
        players: int = 4,
        radius: float = 80.0,
        method: str = "ibr",
        **solver_options: Any,
    ) -> None:
        if not 0 <= int(agent_index) < scenario.n_vehicles:
            raise ValueError(
                f"agent_index {agent_index} is not a vehicle of the scenario (0..{scenario.n_vehicles - 1})"
            )
        for name, value, lo in (("horizon", horizon, 1), ("replan_every", replan_every, 1), ("players", players, 1)):
            if isinstance(value, bool) or not isinstance(value, int) or value < lo:
                raise ValueError(f"{name} must be an integer >= {lo}, got {value!r}")
        if replan_every > horizon:
            raise ValueError(f"replan_every {replan_every} must be at most the horizon {horizon}")
        for name, value in (("replan_distance", replan_distance), ("radius", radius)):
            if value is None and name == "replan_distance":
                continue
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ValueError(f"{name} must be a number > 0 [m], got {value!r}")
        if method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {method!r}")
        self.game = replace(scenario.nominal_game, sigma_dynamics=scenario.true_game.sigma_dynamics)
        self.agent_index = int(agent_index)
        self.n = scenario.n_vehicles
        self.horizon, self.replan_every = int(horizon), int(replan_every)
        self.replan_distance = None if replan_distance is None else float(replan_distance)
        self.players, self.radius = int(players), float(radius)
        self.method, self.solver_options = method, solver_options
        self.max_yaw_rate = float(scenario.config["max_yaw_rate"])
        self._config = scenario.config
        self._belief = scenario.config.get("ego_observation") == "estimate" and self.agent_index == int(
            scenario.config.get("observer", 0)
        )
        self._others = np.array([j for j in range(self.n) if j != self.agent_index], dtype=np.int64)
        self._speed = np.asarray(self.game.speed, dtype=float)
        self._dt = float(self.game.dt)
        # every vehicle's predicted state at the current step: the plan's for its players, straight
        # driving for the others (the next step's prior for what the observation does not show)
        self._predicted = scenario.nominal_initial_states.astype(float).copy()
        self._plan = None  # the current GameSolution
        self._plan_players = np.zeros(0, dtype=np.int64)
        self._plan_start = 0
        self.step = 0
        self._steps = self._solves = self._forced = 0
        self._seconds = self._cpu_seconds = 0.0

    @property
    def timing(self) -> PlannerTiming:
        """The solves and planning seconds since construction."""
        return PlannerTiming(self._steps, self._solves, self._forced, self._seconds, self._cpu_seconds)

    @property
    def plan(self) -> Any:
        """The current plan (a :class:`~gtpslam_env.solver.GameSolution` of the players
        :attr:`plan_players`, from step :attr:`plan_start`), ``None`` before the first step."""
        return self._plan

    @property
    def plan_players(self) -> np.ndarray:
        """The vehicles of the current plan's game, the planner's own first."""
        return self._plan_players.copy()

    @property
    def plan_start(self) -> int:
        return self._plan_start

    def stats(self) -> dict[str, float]:
        """:attr:`timing` as a dict (``steps``, ``solves``, ``forced``, ``seconds``, ``seconds_per_step``,
        ``cpu_seconds``, ``cpu_seconds_per_step``)."""
        t = self.timing
        return {
            "steps": t.steps,
            "solves": t.solves,
            "forced": t.forced,
            "seconds": t.seconds,
            "seconds_per_step": t.seconds_per_step,
            "cpu_seconds": t.cpu_seconds,
            "cpu_seconds_per_step": t.cpu_seconds_per_step,
        }

    def states_seen(self, observation: Any) -> np.ndarray:
        """Every vehicle's state ``(N, 3)`` as the planner reads it from ``observation`` at the current step."""
        states = self._predicted.copy()
        obs = physical(observation, self._config)
        own = np.asarray(obs["state"], dtype=float)
        states[self.agent_index] = own
        seen = np.ones(self.n - 1, dtype=bool) if self._belief else np.asarray(obs["vehicles_mask"], dtype=bool)
        positions = np.asarray(obs["vehicles"], dtype=float)[seen]
        states[self._others[seen], :2] = sensors.position_from_relative(own, positions)
        return states

    def _choose_players(self, states: np.ndarray) -> np.ndarray:
        """The planner's own vehicle and the ``players − 1`` nearest others within ``radius``."""
        d = np.linalg.norm(states[:, :2] - states[self.agent_index, :2], axis=1)
        near = [j for j in np.argsort(d, kind="stable") if j != self.agent_index and d[j] <= self.radius]
        return np.array([self.agent_index, *near[: self.players - 1]], dtype=np.int64)

    def _departed(self, states: np.ndarray) -> bool:
        if self._plan is None or self.replan_distance is None:
            return False
        offset = self.step - self._plan_start
        planned = self._plan.states[:, offset, :2]
        error = np.linalg.norm(states[self._plan_players, :2] - planned, axis=1)
        return bool(error.max() > self.replan_distance)

    def _solve(self, states: np.ndarray) -> None:
        step = self.step
        idx = self._choose_players(states)
        end = min(step + self.horizon, self.game.horizon)
        sub = replace(
            self.game.players(idx).window(step, end),
            initial_states=states[idx].copy(),
            initial_std=np.zeros((idx.size, 3)),
        )
        initial = None
        if self._plan is not None:  # warm start: each player's rest of the previous plan, padded straight
            offset = step - self._plan_start
            u = np.zeros((idx.size, sub.horizon))
            rows = {int(j): r for r, j in enumerate(self._plan_players)}
            for r, j in enumerate(idx):
                if int(j) in rows:
                    old = self._plan.controls[rows[int(j)], offset : offset + sub.horizon]
                    u[r, : old.shape[0]] = old
            initial = (rollout(states[idx], u, sub.speed, sub.dt), u)
        self._plan = solve_equilibrium(sub, method=self.method, initial=initial, **self.solver_options)
        self._plan_players, self._plan_start = idx, step
        self._solves += 1

    def __call__(self, observation: Any, step: int | None = None) -> np.ndarray:
        if step is not None:
            self.step = int(step)
        k = self.step
        states = self.states_seen(observation)
        if not np.all(np.isfinite(states)):
            raise ValueError(f"the observation at step {k} gives non-finite states: {states.tolist()}")
        u = np.zeros(self.n)
        if k < self.game.horizon:
            periodic = self._plan is None or k - self._plan_start >= self.replan_every
            forced = not periodic and self._departed(states)
            if periodic or forced:
                start, cpu = time.perf_counter(), time.process_time()
                self._solve(states)
                self._seconds += time.perf_counter() - start
                self._cpu_seconds += time.process_time() - cpu
                self._forced += int(forced)
            u[self._plan_players] = self._plan.controls[:, k - self._plan_start]
        u = np.clip(u, -self.max_yaw_rate, self.max_yaw_rate)
        self._predicted = rollout(states, u[:, None], self._speed, self._dt)[:, 1]
        self._steps += 1
        self.step = k + 1
        return np.array([u[self.agent_index]], dtype=np.float32)

    act = __call__
