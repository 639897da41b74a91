"""Per-run diagnostics of the plan-deviation model (issue 22): where the error sits and whether
the solve converged, on the benchmark's episodes of one noise level.

For each run (the benchmark's seed of ``(--seed, σ, run)``, so run ``r`` is the episode of the
benchmark's folders) it prints, per estimator spec: the vehicle / landmark RMSE, each vehicle's
position RMSE with the steps at which the ego sensed it (``in view``), whether the solve
converged (``plan_converged``, ``deviation_converged``, the start fit's ``start_moves`` in prior
σ), and with ``--nash-gap`` whether the estimated plans pass ``nash_gap`` in the told game.
``--oracle-starts`` repeats each spec with the never-sensed vehicles' starts told exactly (held at
the truth): what the game could give if those starts were known. Example::

    python examples/diagnostics/plan_deviation.py --preset sparse --noise 0.05 --runs 6 \\
        --estimators gtp-slam:model=plan-deviation motion-priors:model=plan-deviation motion-priors
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import agents
import estimators
from estimators.plan_deviation import solve_plan_deviation
from gtpslam_env.benchmark.experiment import experiment_seed
from gtpslam_env.benchmark.presets import PRESETS
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import nash_gap


def oracle_starts(problem, log):
    """``problem`` with the never-sensed vehicles' starts held at their true starts."""
    game = problem.game
    seen = np.bincount(problem.measurements.relative_returns.target, minlength=game.n_players) > 0
    seen[problem.observer] = True
    init, std = np.array(game.initial_states), np.array(game.initial_std)
    init[~seen], std[~seen] = log.states[~seen, 0], 0.0
    return dataclasses.replace(problem, game=dataclasses.replace(game, initial_states=init, initial_std=std))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--preset", default="sparse", choices=sorted(PRESETS))
    p.add_argument("--noise", type=float, required=True)
    p.add_argument("--runs", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drivers", default=None, choices=("open-loop", "feedback"))
    p.add_argument("--estimators", nargs="+", default=["gtp-slam:model=plan-deviation"])
    p.add_argument("--nash-gap", action="store_true", help="check the plans with nash_gap (one more solve)")
    p.add_argument("--oracle-starts", action="store_true", help="also with the never-sensed starts told exactly")
    args = p.parse_args()
    config = {**PRESETS[args.preset].get("config", {}), "noise_std": args.noise}
    for run in range(args.runs):
        seed = experiment_seed(args.seed, args.noise, run)
        log = agents.play_episode(config=config, seed=seed, drivers=args.drivers)
        problem = log.problem()
        rel = problem.measurements.relative_returns
        in_view = np.bincount(rel.target, minlength=problem.n_players).tolist()
        print(f"run {run} (seed {seed}): steps in view per vehicle {in_view} (observer {problem.observer})")
        cases = [("", problem)] + ([("oracle starts ", oracle_starts(problem, log))] if args.oracle_starts else [])
        for label, prob in cases:
            for spec in args.estimators:
                name, options = estimators.registry.parse_spec(spec)
                est = estimators.make(name, **options).estimate(prob)
                r = rmse(est, log)
                ex = est.diagnostics.extra
                line = (
                    f"  {label}{spec}: {r['position']:.3f} / {r['landmark']:.3f} m, per vehicle "
                    f"{np.round(r['vehicle_position'], 3).tolist()}, converged {est.diagnostics.converged}"
                )
                if ex.get("model") == "plan-deviation":
                    moves = np.round(ex["start_moves"], 3).tolist()
                    line += f" (plan {ex['plan_converged']}, deviation {ex['deviation_converged']}, moves {moves})"
                    if args.nash_gap:
                        game = prob.game.without_interactions() if name == "motion-priors" else prob.game
                        res = solve_plan_deviation(dataclasses.replace(prob, game=game), drivers=ex["drivers"])
                        line += f", nash_gap passed {nash_gap(res.plan_solution, res.plan_game).passed}"
                print(line, flush=True)


if __name__ == "__main__":
    main()
