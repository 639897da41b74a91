"""GTP-SLAM's cost growth with the number of vehicles: N = 4 against N = 16 on a straight road.

Both configs are the default world (3 lanes, 1 km, σ as given) with N vehicles spread over
the three lanes a few car lengths apart (gaps of ``--gap`` metres along each lane), each
asked for one lane change at a staggered step. For each N and seed: the Nash episode, then
``estimators.run(spec, log)``; prints wall time, LM iterations, IBR
rounds, the start fixed point's iterations and the vehicle RMSE, then the ratio of the
median times. Each problem is estimated ``--repeats`` times, the sizes taking turns, and
its fastest time kept (on a shared machine the load changes within a run), both wall
time and the process's CPU time (GTSAM runs single-threaded here, so unloaded the two agree;
under load the CPU time is the steadier measure of the estimator's own cost).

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
    parser.add_argument("--repeats", type=int, default=3, help="estimates per problem; the fastest is kept")
    args = parser.parse_args()
    name, options = estimators.parse_spec(args.estimator)
    est = estimators.make(name, **options)
    logs = {
        (n, seed): agents.play_episode(config={**road_config(n, args.gap), "noise_std": args.noise}, seed=seed)
        for n in args.sizes
        for seed in range(args.seeds)
    }
    best: dict[tuple[int, int], float] = {}
    cpu: dict[tuple[int, int], float] = {}
    results = {}
    for _ in range(args.repeats):
        for key, log in logs.items():
            t0, c0 = time.perf_counter(), time.process_time()
            results[key] = estimators.run(est, log).estimate
            best[key] = min(best.get(key, float("inf")), time.perf_counter() - t0)
            cpu[key] = min(cpu.get(key, float("inf")), time.process_time() - c0)
    medians = {}
    for n in args.sizes:
        for seed in range(args.seeds):
            e, d = results[n, seed], results[n, seed].diagnostics
            print(
                f"N={n:>3} seed {seed}: {best[n, seed]:7.2f} s wall, {cpu[n, seed]:7.2f} s CPU, "
                f"LM it {d.lm_iterations:>4}, IBR rounds {d.ibr_rounds:>3}, "
                f"start it {d.extra.get('start_iterations', 0)}, "
                f"converged {d.converged}, vehicle RMSE {rmse(e, logs[n, seed])['position']:.3f} m"
            )
        medians[n] = tuple(float(np.median([t[n, seed] for seed in range(args.seeds)])) for t in (best, cpu))
    base = args.sizes[0]
    for n in args.sizes[1:]:
        print(
            f"median time N={n} / N={base}: {medians[n][0] / medians[base][0]:.2f}x wall, "
            f"{medians[n][1] / medians[base][1]:.2f}x CPU"
        )


if __name__ == "__main__":
    main()
