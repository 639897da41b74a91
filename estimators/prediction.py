"""The ``prediction`` baseline: what a planner would predict, with no measurements.

The drivers' game (the nominal objectives the estimator is told) solved with every start
held fixed, at the known states and the prior means of the others, by the joint
potential LM (:func:`gtpslam_env.solver.starts.predict`). The starts are not free: real
drivers cannot choose where they start, and leaving them free under their prior lets the
1/d interaction terms, summed over the horizon, push them metres apart (the earlier
``game-prior`` baseline's artefact).

``starts="samples"`` instead averages the predictions from ``samples`` draws of the
uncertain starts from their prior (seeded by ``seed``: deterministic), each warm-started
from the prediction from the means; positions and controls are averaged, headings by
their circular mean.

The landmarks are not predicted (nothing in the game places them): each is placed by
inverting its first return from the *predicted* ego track
(:func:`estimators.initial.landmark_guess`), so the map uses the measurements' first
returns and nothing else. This baseline shows what the measurements add, and guards
against a degenerate benchmark (one where the prediction alone reproduces the truth).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from estimators.base import Diagnostics, Estimate, OptionsEstimator, check_problem
from estimators.initial import landmark_guess
from gtpslam_env import game as game_terms
from gtpslam_env.log import Problem
from gtpslam_env.solver import LMOptions, dead_reckoning
from gtpslam_env.solver.starts import held_starts, predict


@dataclass(frozen=True)
class PredictionOptions:
    starts: Literal["mean", "samples"] = "mean"
    samples: int = 16  # with starts="samples": draws of the uncertain starts
    seed: int = 0  # with starts="samples": the draws' seed
    max_iterations: int = 100  # per LM solve
    # the LM's line search back along an overshooting step (LMOptions.shrink_steps) and its first damping (from
    # dead reckoning the first Gauss-Newton steps are predicted well, ρ ≈ 1, so λ = 1 only halves them): 10-11 → 6
    # LM iterations on the paper preset, the prediction within 3.3e-4 m (docs/speed.md, "The presets' compute")
    shrink_steps: bool = True
    lambda_initial: float = 1e-2

    def __post_init__(self) -> None:
        if self.samples < 1 or self.max_iterations < 1:
            raise ValueError(f"samples and max_iterations must be >= 1, got {self}")
        if not self.lambda_initial > 0:
            raise ValueError(f"lambda_initial must be > 0, got {self.lambda_initial!r}")
        if not isinstance(self.shrink_steps, bool):
            raise ValueError(f"shrink_steps must be True or False, got {self.shrink_steps!r}")


class Prediction(OptionsEstimator):
    """The drivers' game solved from the prior-mean starts, held fixed, with no measurements
    (landmarks from their first returns along the predicted ego track; see the module).

    Its LM shortens steps that overshoot (``shrink_steps``, :class:`~gtpslam_env.solver.LMOptions`) and starts
    its damping at ``lambda_initial``.

    Diagnostics: ``lm_iterations`` (all solves), ``potential`` (the estimation game's
    potential at the estimate, with the landmarks placed as above), ``player_costs`` (of
    the drivers' game from the prior-mean starts); ``extra``: ``starts``, ``samples``
    (solves averaged) and ``landmarks_from`` (``"first returns along the predicted ego track"``).
    """

    name = "prediction"
    Options = PredictionOptions

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        o = self._options
        start = time.perf_counter()
        lm = LMOptions(max_iterations=o.max_iterations, shrink_steps=o.shrink_steps, lambda_initial=o.lambda_initial)
        g = problem.game
        mean = predict(g, initial=dead_reckoning(g), lm_options=lm)
        states, controls = mean.states, mean.controls
        iterations, converged, solves = mean.iterations, mean.converged, 1
        if o.starts == "samples":
            rng = np.random.default_rng(o.seed)
            free = np.array([not g.fixed_initial(i) for i in range(g.n_players)])
            draws = []
            for _ in range(o.samples):
                x0 = g.initial_states + free[:, None] * g.initial_std * rng.standard_normal(g.initial_states.shape)
                sol = predict(replace(g, initial_states=x0), initial=(mean.states, mean.controls), lm_options=lm)
                draws.append(sol)
                iterations += sol.iterations
                converged = converged and sol.converged
            states = np.mean([d.states for d in draws], axis=0)
            theta = np.array([d.states[..., 2] for d in draws])
            states[..., 2] = np.arctan2(np.sin(theta).mean(axis=0), np.cos(theta).mean(axis=0))
            controls = np.mean([d.controls for d in draws], axis=0)
            solves = o.samples
        landmarks = landmark_guess(problem, states[problem.observer])
        potential = game_terms.potential_value(
            states, controls, g, landmarks=landmarks, measurements=problem.measurements
        )
        costs = [game_terms.player_cost_value(i, states, controls, held_starts(g)) for i in range(g.n_players)]
        diagnostics = Diagnostics(
            converged=bool(converged),
            wall_time=time.perf_counter() - start,
            lm_iterations=int(iterations),
            potential=float(potential),
            player_costs=tuple(float(c) for c in costs),
            extra={
                "starts": o.starts,
                "samples": solves,
                "landmarks_from": "first returns along the predicted ego track",
            },
        )
        return Estimate(states, controls, landmarks, diagnostics).check(problem)
