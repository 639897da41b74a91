"""How far GTP-SLAM's start conditioning moves the start priors on the ``dense`` road.

Replays benchmark episodes of a results folder (``examples/suite/dense/`` by default: the
``seed`` column of its ``results.csv`` at the given σ), runs the estimators on each and prints
its RMSE, its worst vehicle, whether it converged, the start fixed point's iterations and last
moves (in prior σ), and the largest shift of a start prior's mean along the road [m]
(``diagnostics.extra["start_prior_shift"]``). The committed dense results show GTP-SLAM not
converging in 48 of 50 episodes at σ 1; this prints what its start fixed point did there.

    python examples/diagnostics/dense_start_conditioning.py --noise 1.0 --runs 0 3
    python examples/diagnostics/dense_start_conditioning.py --noise 0.5 --runs 0 1 --estimators gtp-slam motion-priors
    python examples/diagnostics/dense_start_conditioning.py --runs 0 1 3 --estimators gtp-slam:start_method=newton
"""

from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np

import agents
import estimators
from gtpslam_env.metrics import rmse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("examples/suite/dense"), help="a benchmark folder")
    parser.add_argument("--noise", type=float, default=1.0, help="the σ whose episodes to replay")
    parser.add_argument("--runs", type=int, nargs="+", default=[0], help="run numbers at that σ")
    parser.add_argument("--estimators", nargs="+", default=["gtp-slam"], help="estimator specs")
    args = parser.parse_args()

    spec = json.loads((args.results / "spec.json").read_text())["spec"]
    with open(args.results / "results.csv", newline="") as f:
        seeds = {int(r["run"]): int(r["seed"]) for r in csv.DictReader(f) if float(r["noise_std"]) == args.noise}
    missing = [r for r in args.runs if r not in seeds]
    if missing:
        parser.error(f"--runs {missing}: not in {args.results / 'results.csv'} at σ {args.noise}")
    config = {**spec["config"], "noise_std": args.noise}
    for run in args.runs:
        log = agents.play_episode(config=config, seed=seeds[run], drivers=spec["drivers"])
        for name in args.estimators:
            start = time.process_time()
            result = estimators.run(name, log)
            cpu = time.process_time() - start
            d, extra = result.estimate.diagnostics, result.estimate.diagnostics.extra or {}
            score = rmse(result.estimate, log)
            shift = np.abs(np.asarray(extra.get("start_prior_shift", [np.nan]), dtype=float))
            moves = np.round(np.asarray(extra.get("start_moves", []), dtype=float)[-3:], 3)
            print(
                f"run {run:>3} {name:<16} rmse {score['position']:.3f} m, worst vehicle "
                f"{max(score['vehicle_position']):.2f} m, converged {d.converged}, LM {d.lm_iterations}, "
                f"start iterations {extra.get('start_iterations')} (stop: {extra.get('start_stop')}), "
                f"last moves {moves.tolist()}, "
                f"largest prior shift {np.nanmax(shift):.1f} m, {cpu:.1f} s CPU"
            )


if __name__ == "__main__":
    main()
