"""GTP-SLAM's cost growth with the number of vehicles: N = 4 against N = 16 on a straight road.

Both configs are the default world (3 lanes, 1 km, σ as given) with N vehicles spread over
the three lanes a few car lengths apart (gaps of ``--gap`` metres along each lane), each
asked for one lane change at a staggered step. For each N and seed: the Nash episode, then
``estimators.make(spec).estimate(log.problem())``; prints wall time, LM iterations, IBR
rounds, the start fixed point's iterations and the vehicle RMSE, then the ratio of the
median times. Timings are wall time on this machine (noisy if it is shared).

    python examples/diagnostics/cost_growth.py --seeds 1 --noise 0.1
    python examples/diagnostics/cost_growth.py --sizes 4 8 16 --estimator gtp-slam:starts=free
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import agents
import estimators
from gtpslam_env.metrics import rmse


def road_config(n: int, gap: float = 25.0, lanes: int = 3) -> dict:
    """``n`` vehicles on ``lanes`` lanes, vehicle ``i`` in lane ``i % lanes``, ``gap`` metres
    behind the previous vehicle of its lane (the first ones staggered by ``gap / lanes``), each
    asked to change to a neighbouring lane once, at a step staggered over the first half."""
    start_lanes = [i % lanes for i in range(n)]
    start_offsets = [float(gap * (n // lanes - i // lanes) + (gap / lanes) * (i % lanes)) for i in range(n)]
    changes = []
    for i in range(n):
        lane = start_lanes[i]
        target = lane + 1 if lane + 1 < lanes else lane - 1
        changes.append([i, 30 + (7 * i) % 60, target])
    return {"lanes_count": lanes, "start_lanes": start_lanes, "start_offsets": start_offsets, "lane_changes": changes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4, 16])
    parser.add_argument("--seeds", type=int, default=1, help="seeds 0..n-1 (default 1)")
    parser.add_argument("--noise", type=float, default=0.1)
    parser.add_argument("--gap", type=float, default=25.0, help="[m] along-lane gap between vehicles")
    parser.add_argument("--estimator", default="gtp-slam")
    args = parser.parse_args()
    name, options = estimators.parse_spec(args.estimator)
    est = estimators.make(name, **options)
    medians = {}
    for n in args.sizes:
        config = {**road_config(n, args.gap), "noise_std": args.noise}
        times = []
        for seed in range(args.seeds):
            log = agents.play_episode(config=config, seed=seed)
            problem = log.problem()
            t0 = time.perf_counter()
            e = est.estimate(problem)
            wall = time.perf_counter() - t0
            times.append(wall)
            d = e.diagnostics
            print(
                f"N={n:>3} seed {seed}: {wall:7.2f} s, LM it {d.lm_iterations:>4}, IBR rounds {d.ibr_rounds:>3}, "
                f"start it {d.extra.get('start_iterations', 0)}, converged {d.converged}, "
                f"vehicle RMSE {rmse(e, log)['position']:.3f} m"
            )
        medians[n] = float(np.median(times))
    base = args.sizes[0]
    for n in args.sizes[1:]:
        print(f"median time N={n} / N={base}: {medians[n] / medians[base]:.2f}x")


if __name__ == "__main__":
    main()
