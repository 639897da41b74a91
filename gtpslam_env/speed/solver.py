"""Solver speed on the default scenario's ground-truth game.

Prints IBR (Python-driven LM) wall time, rounds and LM iterations; the joint potential
LM; and the same best responses solved by GTSAM's stock C++ LevenbergMarquardtOptimizer
on the same factor graphs (CustomFactors included), with the speed-up factor.

    python -m gtpslam_env.speed.solver [--repeats 3] [--seed 0]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import best_response, dead_reckoning, nash_gap, solve_ibr, solve_potential


def _replay_best_responses(game, order, tol: float, max_rounds: int) -> dict[str, float]:
    """Run IBR, solving every best response with both engines from the same start.

    The trajectory continues with the Python LM's answer; returns total times,
    iterations and the largest difference between the two engines' answers.
    """
    states, controls = dead_reckoning(game)
    totals = {"python_time": 0.0, "gtsam_time": 0.0, "python_iters": 0, "gtsam_iters": 0, "max_diff": 0.0, "n": 0}
    for _ in range(max_rounds):
        change = 0.0
        for i in order:
            t0 = time.perf_counter()
            ours = best_response(i, game, states, controls)
            t1 = time.perf_counter()
            stock = best_response(i, game, states, controls, engine="gtsam")
            t2 = time.perf_counter()
            totals["python_time"] += t1 - t0
            totals["gtsam_time"] += t2 - t1
            totals["python_iters"] += ours.iterations
            totals["gtsam_iters"] += stock.iterations
            totals["max_diff"] = max(totals["max_diff"], float(np.abs(ours.states - stock.states)[..., :2].max()))
            totals["n"] += 1
            change = max(change, ours.change)
            states, controls = ours.states, ours.controls
        if change < tol:
            break
    return totals


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3, help="timed runs of each solver (median reported)")
    args = parser.parse_args(argv)

    scenario = make_scenario(validate_config(), seed=args.seed)
    game = scenario.true_game
    print(f"default scenario, seed {args.seed}: N={game.n_players}, K={game.horizon}")

    first = time.perf_counter()
    ibr = solve_ibr(game)
    first = time.perf_counter() - first
    ibr_times = [solve_ibr(game).wall_time for _ in range(args.repeats)]
    print(
        f"IBR (Python LM):      {statistics.median(ibr_times):.3f} s median of {args.repeats} "
        f"(first call {first:.3f} s), rounds {ibr.rounds}, LM iterations {ibr.iterations}, "
        f"converged {ibr.converged}, last-round change {ibr.max_change:.1e} m"
    )
    pot = solve_potential(game)
    pot_times = [solve_potential(game).wall_time for _ in range(args.repeats)]
    print(
        f"joint potential LM:   {statistics.median(pot_times):.3f} s median, LM iterations {pot.iterations}, "
        f"converged {pot.converged}, potential {pot.potential:.6f} (IBR {ibr.potential:.6f})"
    )
    print(f"IBR vs joint: max position difference {np.abs(ibr.states - pot.states)[..., :2].max():.1e} m")
    gap_ibr = nash_gap(ibr, game)
    gap_pot = nash_gap(pot, game)
    print(
        "Nash check (max relative gain of a unilateral deviation): "
        f"IBR {gap_ibr.max_gap:.1e}, joint {gap_pot.max_gap:.1e}"
    )

    order = (1, 2, 3, 0)
    replay = _replay_best_responses(game, order, 1e-3, 50)
    speedup = replay["gtsam_time"] / replay["python_time"]
    print(
        f"same {replay['n']} best responses: Python LM {replay['python_time']:.3f} s "
        f"({replay['python_iters']} iterations), GTSAM C++ LM {replay['gtsam_time']:.3f} s "
        f"({replay['gtsam_iters']} iterations): speed-up {speedup:.1f}x, "
        f"max difference {replay['max_diff']:.1e} m"
    )
    stock = solve_ibr(game, engine="gtsam")
    print(
        f"IBR with GTSAM C++ LM: {stock.wall_time:.3f} s, rounds {stock.rounds}, LM iterations {stock.iterations}: "
        f"speed-up {stock.wall_time / statistics.median(ibr_times):.1f}x"
    )
    stock_pot = solve_potential(game, engine="gtsam")
    print(
        f"joint potential with GTSAM C++ LM: {stock_pot.wall_time:.3f} s, iterations {stock_pot.iterations}: "
        f"speed-up {stock_pot.wall_time / statistics.median(pot_times):.1f}x"
    )


if __name__ == "__main__":
    main()
