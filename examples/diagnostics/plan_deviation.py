"""Per-run diagnostics of the plan-deviation model (issue 22): where the error sits and whether
the solve converged, on the benchmark's episodes of one noise level.

For each run (the benchmark's seed of ``(--seed, σ, run)``, so run ``r`` is the episode of the
benchmark's folders) it prints, per estimator spec: the vehicle / landmark RMSE, each vehicle's
position RMSE with the steps at which the ego sensed it (``in view``), whether the solve
converged (``plan_converged``, ``deviation_converged``, the start fit's ``start_moves`` in prior
σ), and with ``--nash-gap`` whether the estimated plans pass ``nash_gap`` in the told game.
``--oracle-starts`` repeats each spec with the never-sensed vehicles' starts told exactly (held at
the truth): what the game could give if those starts were known.

``--secants`` prints, per uncertain start, how much the plans' controls move per prior σ of a
start move along the road, across it and in heading (the start player's own controls and the
others'), by secants of the equilibrium and by the Gauss–Newton response, and how far the two
differ: the measurement behind taking secants along the road only
(:func:`gtpslam_env.solver.plan_deviation.secant_start_response`). ``--start-profile J``
evaluates the start fit's objective ``J(s)`` (start prior plus the deviation problem's minimum
with the plans re-solved from ``s``) along vehicle ``J``'s along-road start, the other starts at
the truth, and splits the deviation problem's cost by term: where the data pull that start.
Examples::

    python examples/diagnostics/plan_deviation.py --preset sparse --noise 0.05 --runs 6 \\
        --estimators gtp-slam:model=plan-deviation motion-priors:model=plan-deviation motion-priors
    python examples/diagnostics/plan_deviation.py --preset sparse --noise 0.05 --runs 3 --secants --estimators
    python examples/diagnostics/plan_deviation.py --preset sparse --noise 0.05 --runs 2 --start-profile 2 \\
        --estimators
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

import agents
import estimators
from estimators.initial import landmark_guess
from estimators.plan_deviation import SECANT_STEP, planning_game, solve_plan_deviation
from gtpslam_env.benchmark.experiment import experiment_seed
from gtpslam_env.benchmark.presets import PRESETS
from gtpslam_env.metrics import rmse
from gtpslam_env.solver import LMOptions, nash_gap, solve_potential
from gtpslam_env.solver.lm import levenberg_marquardt
from gtpslam_env.solver.lq import state_deviation
from gtpslam_env.solver.plan_deviation import (
    Plan,
    build_deviation_problem,
    plan_start_response,
    process_std,
    road_basis,
    secant_start_response,
)
from gtpslam_env.solver.starts import held_starts

TIGHT = LMOptions(lambda_initial=1e-6, relative_tol=1e-12, absolute_tol=1e-14, step_tol=1e-10, max_iterations=50)


def _drivers_game(problem):
    game = planning_game(problem.game, problem.planning_dynamics_std)
    uncertain = tuple(i for i in range(game.n_players) if not game.fixed_initial(i))
    std = np.where(game.initial_std > 0, game.initial_std, 1.0)
    return game, uncertain, std


def print_secants(problem) -> None:
    """The plans' start response per prior σ along / across the road and in heading: secant and Gauss–Newton."""
    game, uncertain, std = _drivers_game(problem)
    held = held_starts(game)
    eq = solve_potential(held, initial=solve_potential(held), lm_options=TIGHT)
    steps = SECANT_STEP * std[list(uncertain)]
    full = []  # every direction by secants: the reference
    for m, j in enumerate(uncertain):
        cols = []
        for d in road_basis(eq.states[j, 0, 2]):
            h = float(np.linalg.norm(d * steps[m]))
            moved = eq.states[:, 0].copy()
            moved[j] += h * d
            cols.append(
                (solve_potential(held_starts(game, moved), initial=eq, lm_options=TIGHT).controls - eq.controls) / h
            )
        full.append(cols)
    gn = plan_start_response(held, eq.states, eq.controls, uncertain)
    used = secant_start_response(
        held, eq.states, eq.controls, uncertain, steps, lambda g, w: solve_potential(g, initial=w, lm_options=TIGHT)
    )
    for m, j in enumerate(uncertain):
        basis = road_basis(eq.states[j, 0, 2])
        gn_road = np.einsum("dc,c...->d...", basis, gn.controls[m])
        used_road = np.einsum("dc,c...->d...", basis, used.controls[m])
        for d, name in enumerate(("along", "across", "heading")):
            ref = full[m][d] * np.linalg.norm(basis[d] * std[j])
            g, u = gn_road[d] * np.linalg.norm(basis[d] * std[j]), used_road[d] * np.linalg.norm(basis[d] * std[j])
            own, others = np.linalg.norm(ref[j]), np.linalg.norm(np.delete(ref, j, axis=0))
            print(
                f"  start {j} {name:7s}: |du| per prior σ own {own:.2e}, others {others:.2e}; "
                f"Gauss-Newton off by {np.linalg.norm(g - ref) / np.linalg.norm(ref):.1%}, "
                f"the response used off by {np.linalg.norm(u - ref) / np.linalg.norm(ref):.1%}"
            )


def print_start_profile(problem, log, vehicle: int) -> None:
    """J(s) along ``vehicle``'s along-road start, the other starts true, and the deviation cost by term."""
    game, uncertain, std = _drivers_game(problem)
    if vehicle not in uncertain:
        raise SystemExit(f"--start-profile {vehicle}: not an uncertain start (uncertain: {list(uncertain)})")
    sigma_w = process_std(game, problem.process_noise_std)
    true = np.array(log.states[:, 0], dtype=float)
    eq = solve_potential(held_starts(game, true))
    gap = np.abs(eq.controls - log.controls).max()
    print(f"  the drivers' game from the true starts vs the logged controls: max |du| {gap:.1e}")
    mask = np.isin(np.arange(game.n_players), uncertain)
    along = road_basis(true[vehicle, 2])[0]
    for t in np.linspace(-1.5, 1.5, 7):
        s = true.copy()
        s[vehicle] += t * std[vehicle, 0] * along
        sol = solve_potential(held_starts(game, s), initial=eq)
        at = dataclasses.replace(game, initial_states=s, initial_std=np.zeros_like(game.initial_std))
        guess = landmark_guess(problem, sol.states[problem.observer])
        dp = build_deviation_problem(
            at, Plan(sol.states, sol.controls), sigma_w, sol.states, sol.controls, guess, problem.measurements
        )
        d = levenberg_marquardt(dp, LMOptions())
        prior = float(np.sum((state_deviation(s, game.initial_states)[mask] / std[mask]) ** 2))
        values = dp.layout.to_values(*d.arrays)
        terms: dict[str, float] = {}
        for term in dp.terms:
            label = type(term).__name__.removesuffix("Term") + (f" {term.i}" if hasattr(term, "i") else "")
            terms[label] = terms.get(label, 0.0) + 2.0 * sum(f.error(values) for f in term.factors)
        split = ", ".join(f"{k} {v:.1f}" for k, v in terms.items() if v > 0.05)
        print(f"  start {vehicle} {t:+.2f} prior σ from the truth: J {d.cost + prior:.2f} (prior {prior:.2f}; {split})")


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
    p.add_argument("--estimators", nargs="*", default=["gtp-slam:model=plan-deviation"])
    p.add_argument("--nash-gap", action="store_true", help="check the plans with nash_gap (one more solve)")
    p.add_argument("--oracle-starts", action="store_true", help="also with the never-sensed starts told exactly")
    p.add_argument("--secants", action="store_true", help="the start response per direction: secant and Gauss-Newton")
    p.add_argument(
        "--start-profile", type=int, default=None, metavar="J", help="J(s) along vehicle J's along-road start"
    )
    args = p.parse_args()
    config = {**(PRESETS[args.preset].get("config") or {}), "noise_std": args.noise}
    for run in range(args.runs):
        seed = experiment_seed(args.seed, args.noise, run)
        log = agents.play_episode(config=config, seed=seed, drivers=args.drivers)
        problem = log.problem()
        rel = problem.measurements.relative_returns
        in_view = np.bincount(rel.target, minlength=problem.n_players).tolist()
        print(f"run {run} (seed {seed}): steps in view per vehicle {in_view} (observer {problem.observer})")
        if args.secants:
            print_secants(problem)
        if args.start_profile is not None:
            print_start_profile(problem, log, args.start_profile)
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
