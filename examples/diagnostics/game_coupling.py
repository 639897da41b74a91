"""Which game terms move GTP-SLAM's ego and map? A diagnostic, not part of the benchmark.

For a few seeds it runs ``gtp-slam`` on the episode's problem as told (default), on the same
problem with the estimation game's dynamics σ scaled down (so the game terms can move the
states less directly: the drivers could only act through their controls), and with the 1/d
interaction terms removed, and prints the median position / ego / landmark RMSE beside
bundle adjustment's. Run from the repository root::

    python examples/diagnostics/game_coupling.py --setting sparse --noise 0.5 --seeds 4
"""

from __future__ import annotations

import argparse
import dataclasses
import math

import numpy as np

import agents
import estimators
from gtpslam_env.metrics import rmse

SETTINGS = {
    "dense": {},
    "sparse": {"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2 * math.pi / 3},
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--setting", choices=sorted(SETTINGS), default="sparse")
    parser.add_argument("--noise", type=float, default=0.5)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--dynamics-scale", type=float, default=0.25)
    args = parser.parse_args()
    config = {**SETTINGS[args.setting], "noise_std": args.noise}
    results: dict[str, list[tuple[float, float, float]]] = {}
    for seed in range(args.seeds):
        log = agents.play_episode(config=config, seed=seed)
        problem = log.problem()
        game = problem.game
        variants = {
            "gtp-slam (as told)": problem,
            f"gtp-slam, dynamics σ × {args.dynamics_scale}": dataclasses.replace(
                problem, game=dataclasses.replace(game, sigma_dynamics=game.sigma_dynamics * args.dynamics_scale)
            ),
            "gtp-slam, no interactions": dataclasses.replace(problem, game=game.without_interactions()),
        }
        runs = [(name, "gtp-slam", p) for name, p in variants.items()] + [
            ("bundle-adjustment", "bundle-adjustment", problem)
        ]
        for label, name, p in runs:
            m = rmse(estimators.run(name, p).estimate, log)
            results.setdefault(label, []).append((m["position"], m["ego_position"], m["landmark"]))
    print(f"{args.setting}, σ = {args.noise}, seeds 0..{args.seeds - 1}: median RMSE [m] (vehicles, ego, landmarks)")
    for label, values in results.items():
        med = np.median(np.array(values), axis=0)
        print(f"  {label:<34} {med[0]:.3f}  {med[1]:.3f}  {med[2]:.3f}")


if __name__ == "__main__":
    main()
