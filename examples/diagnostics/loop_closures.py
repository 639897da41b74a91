"""What the ring's loop closures buy: the ego's position error at the end of lap 2, with its
returns to the landmarks it mapped on lap 1 and without them (the same episode, the same
estimator; :mod:`gtpslam_env.loop_closures`).

Each seed plays one ``ring`` episode with the scenario's drivers (feedback Nash; one solve,
cached across seeds), cuts the ego's problem at the step it completes lap 2, and runs each
estimator twice: on that problem, and on it with every lap-2 return of a lap-1 landmark
removed. Prints each seed's errors and, per estimator, the paired summary: the medians, the
median of the paired differences (without − with) and of the ratios, and in how many seeds the
revisits helped.

    python examples/diagnostics/loop_closures.py --seeds 10
    python examples/diagnostics/loop_closures.py --seeds 10 --estimators bundle-adjustment,gtp-slam --noise 0.5
"""

from __future__ import annotations

import argparse
import time

import numpy as np

import agents
import estimators
from gtpslam_env.loop_closures import measure_seed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--noise", type=float, default=None, help="noise_std (default: the config's, 0.1)")
    parser.add_argument(
        "--estimators",
        default="bundle-adjustment,motion-priors,gtp-slam",
        help="comma-separated estimator specs (default: bundle-adjustment,motion-priors,gtp-slam)",
    )
    args = parser.parse_args()
    config = {"scenario": "ring"}
    if args.noise is not None:
        config["noise_std"] = args.noise
    specs = [s for s in args.estimators.split(",") if s]
    made = {spec: estimators.make(spec) for spec in specs}
    rows: dict[str, list] = {spec: [] for spec in specs}
    header = f"{'seed':>4} {'estimator':<20} {'lap 1':>6} {'lap 2':>6} {'revisits':>9} {'with [m]':>9} {'without':>9}"
    print(header + "  time")
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        log = agents.play_episode(config=config, seed=seed)
        for spec, est in made.items():
            start = time.perf_counter()
            r = measure_seed(log, est)
            rows[spec].append(r)
            print(
                f"{seed:>4} {spec:<20} {r.lap_step:>6} {r.step:>6} {r.revisit_returns:>9} "
                f"{r.error_with:>9.3f} {r.error_without:>9.3f}  {time.perf_counter() - start:.1f} s",
                flush=True,
            )
    noise = config.get("noise_std", 0.1)
    print(f"\nring, {args.seeds} seeds, noise_std {noise}: the ego's position error at the end of lap 2 [m]")
    print(f"{'estimator':<20} {'with':>8} {'without':>8} {'diff med':>9} {'ratio med':>10} {'helped':>8}")
    for spec, results in rows.items():
        w = np.array([r.error_with for r in results])
        wo = np.array([r.error_without for r in results])
        print(
            f"{spec:<20} {np.median(w):>8.3f} {np.median(wo):>8.3f} {np.median(wo - w):>9.3f} "
            f"{np.median(wo / np.maximum(w, 1e-12)):>10.2f} {int(np.sum(w < wo)):>4}/{len(w)}"
        )


if __name__ == "__main__":
    main()
