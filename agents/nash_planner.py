"""A game-theoretic planner for the ego: a receding-horizon Nash game solved from what it observes.

:class:`NashPlannerAgent` (the built-in ego policy ``"nash-planner"`` of ``gtpslam evaluate``)
drives one vehicle, by default the ego ``vehicle_0``. Every ``replan_every`` steps, and whenever
what it observes has departed from its plan by more than ``replan_distance`` metres, it solves the
driving game over the next ``horizon`` steps from the states it reads in its observation, with the
one equilibrium solver of the package (:class:`agents.nash.RecedingHorizonNash`, iterative best
response on the GTSAM factor graphs, warm-started from its previous plan), and plays its own share
of that equilibrium until the next solve.

What it reads (:func:`gtpslam_env.observation.physical` undoes the observation's normalisation and
the flat layout with the scenario's documented constants):

- its own state ``(px, py, θ)``: the observation's ``"state"``;
- every other vehicle's position: the observation's ``"vehicles"`` entry (its position in the
  planner's frame) turned into a world position (:func:`gtpslam_env.sensors.position_from_relative`).
  On the truth (``ego_observation="true"``) only the slots of ``vehicles_mask`` hold a return; an
  unsensed vehicle keeps the position its last plan predicted. On a belief
  (``ego_observation="estimate"`` with an online estimator) every slot holds the estimate, used
  for all;
- the others' headings, which no observation shows: the headings its last plan predicted for this
  step (at the first step, the road's direction at the scenario's nominal starts).

So on the truth it plans from noisy returns (σ = ``noise_std``), and on a belief from the online
estimator's estimate: the difference of its scores is what the estimate costs (or buys) a planner.

The game it solves is the one an estimator is told (``scenario.nominal_game``: the drivers'
nominal objectives and lane plans, no hidden driver variation), with the drivers' own dynamics
weight (``true_game.sigma_dynamics``; the told game widens it by the process noise, which suits an
estimator but would let a planner bend its kinematics). Its yaw rates are clipped to
``max_yaw_rate``.

Speed. One IBR solve of the ``N``-player game over ``horizon`` steps per re-plan; :attr:`timing`
(and :meth:`NashPlannerAgent.stats`) counts the solves and the seconds spent planning. The defaults
(``horizon=25`` steps = 5 s, ``replan_every=5`` steps = 1 s, ``replan_distance=1.0`` m) keep a
100-episode evaluation of the 8-vehicle scenarios to minutes; ``docs/tasks.md`` gives the measured
planning time per step.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from agents.nash import RecedingHorizonNash
from gtpslam_env import sensors
from gtpslam_env.observation import physical
from gtpslam_env.scenario import Scenario


@dataclass(frozen=True)
class PlannerTiming:
    """How often a planner solved and how long it took (wall clock, one episode or more)."""

    steps: int  # steps it acted at
    solves: int  # equilibrium solves (periodic and forced)
    forced: int  # of which forced by a departure from the plan
    seconds: float  # spent in the solves

    @property
    def seconds_per_step(self) -> float:
        return self.seconds / self.steps if self.steps else 0.0


class _Planner(RecedingHorizonNash):
    """:class:`RecedingHorizonNash` that can also be told to re-plan now (a departure from its plan)."""

    def controls_now(self, step: int, states: np.ndarray, force: bool) -> np.ndarray:
        if step >= self.game.horizon:
            return np.zeros(self.game.n_players)
        periodic = self.plan is None or step - self.plan_start >= self.replan_every
        if force and not periodic:
            self._replan(step, np.asarray(states, dtype=float))
        return self.controls(step, states)


class NashPlannerAgent:
    """The receding-horizon game-theoretic planner (see the module docstring).

    Built like every driver of the opponent protocol (:mod:`gtpslam_env.opponents`):
    ``NashPlannerAgent(scenario, agent_index=0, **options)`` once per episode, then called
    ``agent(observation, step)`` (or ``agent.act(...)``) once per step with the observation (dict or
    flat, normalised or not, as the scenario's config has it); returns the yaw rate ``(1,)`` float32.

    Args:
        scenario: the episode's :class:`~gtpslam_env.scenario.Scenario`.
        agent_index: the vehicle it drives (default 0, the ego).
        horizon: steps of each solved game (default 25, 5 s at 5 Hz).
        replan_every: steps between periodic solves (default 5).
        replan_distance: [m] re-plan early when a vehicle's observed position is farther than this
            from where the current plan put it (``None``: only periodic solves).
        method: ``"ibr"`` (the paper's) or ``"potential"``; ``solver_options`` go to the solver
            (:func:`agents.nash.solve_equilibrium`).
    """

    uses_world_state = False

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int = 0,
        *,
        horizon: int = 25,
        replan_every: int = 5,
        replan_distance: float | None = 1.0,
        method: str = "ibr",
        **solver_options: Any,
    ) -> None:
        if not 0 <= int(agent_index) < scenario.n_vehicles:
            raise ValueError(
                f"agent_index {agent_index} is not a vehicle of the scenario (0..{scenario.n_vehicles - 1})"
            )
        if replan_distance is not None and not (
            isinstance(replan_distance, (int, float)) and not isinstance(replan_distance, bool) and replan_distance > 0
        ):
            raise ValueError(f"replan_distance must be None or a number > 0 [m], got {replan_distance!r}")
        game = replace(scenario.nominal_game, sigma_dynamics=scenario.true_game.sigma_dynamics)
        self.planner = _Planner(game, replan_every=replan_every, method=method, horizon=horizon, **solver_options)
        self.agent_index = int(agent_index)
        self.n = scenario.n_vehicles
        self.replan_distance = None if replan_distance is None else float(replan_distance)
        self.max_yaw_rate = float(scenario.config["max_yaw_rate"])
        self._config = scenario.config
        self._belief = scenario.config.get("ego_observation") == "estimate" and self.agent_index == int(
            scenario.config.get("observer", 0)
        )
        self._others = np.array([j for j in range(self.n) if j != self.agent_index], dtype=np.int64)
        self._guess = scenario.nominal_initial_states.copy()
        self.step = 0
        self._steps = self._forced = 0
        self._seconds = 0.0

    @property
    def timing(self) -> PlannerTiming:
        """The solves and planning seconds since construction."""
        return PlannerTiming(self._steps, self.planner.solves, self._forced, self._seconds)

    def stats(self) -> dict[str, float]:
        """:attr:`timing` as a dict (``steps``, ``solves``, ``forced``, ``seconds``, ``seconds_per_step``)."""
        t = self.timing
        return {
            "steps": t.steps,
            "solves": t.solves,
            "forced": t.forced,
            "seconds": t.seconds,
            "seconds_per_step": t.seconds_per_step,
        }

    def states_seen(self, observation: Any) -> np.ndarray:
        """Every vehicle's state ``(N, 3)`` as the planner reads it from ``observation`` at the current step."""
        plan = self.planner.plan
        if plan is not None:
            offset = min(self.step - self.planner.plan_start, plan.states.shape[1] - 1)
            states = plan.states[:, offset].copy()
        else:
            states = self._guess.copy()
        obs = physical(observation, self._config)
        own = np.asarray(obs["state"], dtype=float)
        states[self.agent_index] = own
        seen = np.ones(self.n - 1, dtype=bool) if self._belief else np.asarray(obs["vehicles_mask"], dtype=bool)
        positions = np.asarray(obs["vehicles"], dtype=float)[seen]
        states[self._others[seen], :2] = sensors.position_from_relative(own, positions)
        return states

    def _departed(self, states: np.ndarray) -> bool:
        plan = self.planner.plan
        if plan is None or self.replan_distance is None:
            return False
        offset = self.step - self.planner.plan_start
        if offset >= plan.states.shape[1]:
            return True
        error = np.linalg.norm(states[:, :2] - plan.states[:, offset, :2], axis=1)
        return bool(error.max() > self.replan_distance)

    def __call__(self, observation: Any, step: int | None = None) -> np.ndarray:
        if step is not None:
            self.step = int(step)
        states = self.states_seen(observation)
        if not np.all(np.isfinite(states)):
            raise ValueError(f"the observation at step {self.step} gives non-finite states: {states.tolist()}")
        plan = self.planner.plan
        force = plan is not None and self.step - self.planner.plan_start < self.planner.replan_every
        force = force and self._departed(states)
        solves = self.planner.solves
        start = time.perf_counter()
        u = self.planner.controls_now(self.step, states, force)
        if self.planner.solves != solves:
            self._seconds += time.perf_counter() - start
            self._forced += int(force)
        self._steps += 1
        self.step += 1
        action = float(np.clip(u[self.agent_index], -self.max_yaw_rate, self.max_yaw_rate))
        return np.array([action], dtype=np.float32)

    act = __call__
