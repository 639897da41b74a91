"""Start bias: how far each estimator puts the non-ego vehicles' starts along the road.

For each setting (``dense``: every vehicle in view, the paper's; ``sparse``: inter-vehicle
returns cut to 15 m and a 2π/3 forward field of view, so the two vehicles behind the ego
are never seen), each σ and each estimator: the mean over seeds of the signed along-road
error ``x̂_0 − x_0`` of each non-ego start, the median position RMSE and the median time.

    python -m gtpslam_env speed start_bias [--seeds 6] [--noise 0.1 0.5]
        [--estimators gtp-slam gtp-slam:starts=free bundle-adjustment prediction]
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

import numpy as np

SETTINGS = {
    "dense": {},
    "sparse": {"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2 * math.pi / 3},
}
DEFAULT = ("gtp-slam", "gtp-slam:starts=free", "bundle-adjustment", "prediction")


def measure(specs: Sequence[str], noise: Sequence[float], seeds: int, settings: Sequence[str]) -> list[dict]:
    """One row per (setting, σ, estimator): start bias per non-ego vehicle, medians of RMSE and time."""
    import agents
    import estimators
    from gtpslam_env.metrics import rmse

    built = [(spec, estimators.make(spec)) for spec in specs]
    rows = []
    for setting in settings:
        for sigma in noise:
            logs = [agents.play_episode(config={**SETTINGS[setting], "noise_std": sigma}, seed=s) for s in range(seeds)]
            for spec, est in built:
                bias, pos, wall = [], [], []
                for log in logs:
                    e = estimators.run(est, log).estimate
                    bias.append(e.states[:, 0, 0] - log.states[:, 0, 0])
                    pos.append(rmse(e, log)["position"])
                    wall.append(e.diagnostics.wall_time)
                observer = int(logs[0].config["observer"])
                mean_bias = np.mean(bias, axis=0)
                rows.append(
                    {
                        "setting": setting,
                        "noise_std": sigma,
                        "estimator": spec,
                        "start_bias": {j: float(mean_bias[j]) for j in range(len(mean_bias)) if j != observer},
                        "position": float(np.median(pos)),
                        "wall_time": float(np.median(wall)),
                    }
                )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gtpslam speed start_bias", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6, help="episodes per setting and σ (default 6)")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.1, 0.5])
    parser.add_argument("--settings", nargs="+", choices=sorted(SETTINGS), default=list(SETTINGS))
    parser.add_argument("--estimators", nargs="+", default=list(DEFAULT))
    args = parser.parse_args(argv)
    rows = measure(args.estimators, args.noise, args.seeds, args.settings)
    print(f"seeds 0..{args.seeds - 1}; start bias = mean over seeds of x̂_0 − x_0 [m] (along the road)")
    print(f"{'setting':<7} {'sigma':>5}  {'estimator':<24} {'start bias per vehicle [m]':<30} {'RMSE':>6} {'time':>6}")
    for r in rows:
        bias = "  ".join(f"{j}:{b:+6.2f}" for j, b in r["start_bias"].items())
        print(
            f"{r['setting']:<7} {r['noise_std']:>5.2f}  {r['estimator']:<24} {bias:<30} "
            f"{r['position']:>6.2f} {r['wall_time']:>6.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
