"""Where the oracle's gain under driver variation comes from, and what gtp-slam-inverse recovers of it.

On the benchmark's episodes (base seed 0, runs 0 … N−1 at one σ, ``--driver-variation``), GTP-SLAM
told each combination of objectives: the nominal ones (gtp-slam), the true ones (the oracle), the
true lane offsets with nominal weights and vice versa, the offsets gtp-slam-inverse estimated
with the true weights, and its estimated objectives with the part of the offsets' error shared by
an episode's drivers removed (an oracle correction), or the rest removed. Prints the median
vehicle RMSE of each, the inverse's own, the regression slope of its estimated on the true lane
offsets (1: unbiased; 0: the prior) and the RMS of the shared and the remaining offset error.
``--first-solve nominal`` runs the inverse as it was before its first solve freed the drivers' lanes.

    python examples/diagnostics/objective_gain.py --noise 0.5 --runs 20
    python examples/diagnostics/objective_gain.py --noise 0.5 --runs 12 --first-solve nominal
    python examples/diagnostics/objective_gain.py --noise 0.3 --runs 12 --drivers feedback
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np

import agents
import estimators
from gtpslam_env.benchmark.experiment import experiment_seed, true_objectives
from gtpslam_env.benchmark.presets import DRIVER_VARIATION
from gtpslam_env.game import with_objectives
from gtpslam_env.metrics import rmse


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--noise", type=float, default=0.5)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--first-solve", choices=("free-lanes", "nominal"), default="free-lanes")
    parser.add_argument("--drivers", choices=("open-loop", "feedback"), default="open-loop")
    args = parser.parse_args()
    gtp_slam = estimators.make("gtp-slam")
    rows: dict[str, list[float]] = {}
    true_b, est_b, shared, rest = [], [], [], []
    for run in range(args.runs):
        seed = experiment_seed(0, args.noise, run)
        log = agents.play_episode(config={**DRIVER_VARIATION, "noise_std": args.noise}, seed=seed, drivers=args.drivers)
        problem, ego = log.problem(), int(log.config["observer"])
        b, s = true_objectives(log)
        b, s = np.array(b, dtype=float), np.array(s, dtype=float)
        b[ego], s[ego] = 0.0, 0.0  # the problem already tells the ego its own objective

        def told(offsets, log_scales, problem=problem, log=log):
            game = with_objectives(problem.game, offsets, log_scales)
            return rmse(estimators.run(gtp_slam, replace(problem, game=game)).estimate, log)["position"]

        inverse = estimators.run(estimators.make("gtp-slam-inverse", first_solve=args.first_solve), problem).estimate
        fitted = inverse.diagnostics.extra["objectives"]
        b_hat = np.array([o["lane_offset"] for o in fitted], dtype=float)
        s_hat = np.array([o["log_weights"] for o in fitted], dtype=float)
        others = [j for j in range(log.n_vehicles) if j != ego]
        common = np.zeros_like(b)
        common[others] = np.mean(b_hat[others] - b[others])  # the offsets' error shared by the drivers
        none_b, none_s = np.zeros_like(b), np.zeros_like(s)
        cells = {
            "nominal (gtp-slam)": told(none_b, none_s),
            "true (oracle)": told(b, s),
            "true offsets, nominal weights": told(b, none_s),
            "nominal offsets, true weights": told(none_b, s),
            "inverse's offsets, true weights": told(b_hat, s),
            "inverse's, shared error removed": told(b_hat - common, s_hat),
            "inverse's, the rest removed": told(b + common, s_hat),
            "gtp-slam-inverse": rmse(inverse, log)["position"],
        }
        for name, value in cells.items():
            rows.setdefault(name, []).append(value)
        true_b += b[others].tolist()
        est_b += b_hat[others].tolist()
        shared.append(common[others[0]])
        rest += (b_hat - b - common)[others].tolist()
        print(f"run {run}: " + ", ".join(f"{v:.3f}" for v in cells.values()), flush=True)
    print(
        f"\nσ = {args.noise}, {args.runs} episodes with driver variation ({args.drivers} drivers), "
        f"first solve {args.first_solve}; median vehicle RMSE [m], GTP-SLAM told:"
    )
    for name, values in rows.items():
        print(f"  {name:<34} {np.median(values):.3f}")
    tb, eb = np.array(true_b), np.array(est_b)
    slope = float(np.polyfit(tb, eb, 1)[0])
    error, prior = np.sqrt(np.mean((eb - tb) ** 2)), np.sqrt(np.mean(tb**2))
    print(f"lane offsets: RMSE {error:.3f} m (prior {prior:.3f} m), slope of estimated on true {slope:.2f}")
    print(
        f"offset error shared by an episode's drivers: RMS {np.sqrt(np.mean(np.square(shared))):.3f} m; "
        f"the rest: RMS {np.sqrt(np.mean(np.square(rest))):.3f} m"
    )


if __name__ == "__main__":
    main()
