"""Estimator speed: wall time, LM iterations and IBR rounds of each estimator on Nash
episodes of the default scenario at σ = 0.05 and σ = 0.5 (with their RMSE, for context).

    python -m gtpslam_env.speed.estimators [--seeds 3] [--estimators gtp-slam potential ...]
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

import numpy as np

DEFAULT = ("gtp-slam", "potential", "bundle-adjustment", "prediction", "gtp-slam:init=cold")


def measure(
    specs: Sequence[str], noise: Sequence[float], seeds: int, config: dict | None = None
) -> list[dict[str, float | str]]:
    """One row per (σ, estimator): medians over ``seeds`` episodes (``config`` on top of the
    default scenario), each run with :func:`estimators.run` (an oracle is given the log's oracle
    problem, as in the benchmark)."""
    import agents
    import estimators
    from gtpslam_env.metrics import rmse

    built = [(spec, estimators.make(spec)) for spec in specs]
    rows = []
    for sigma in noise:
        logs = [agents.play_episode(config={**(config or {}), "noise_std": sigma}, seed=s) for s in range(seeds)]
        for spec, est in built:
            estimators.run(est, logs[0])  # warm-up (imports, caches)
            runs = []
            for log in logs:
                e = estimators.run(est, log).estimate
                m = rmse(e, log)
                d = e.diagnostics
                runs.append((d.wall_time, d.lm_iterations, d.ibr_rounds, m["position"], m["landmark"]))
            med = np.median(np.array(runs), axis=0)
            rows.append(
                {
                    "noise_std": sigma,
                    "estimator": spec,
                    "wall_time": med[0],
                    "lm_iterations": med[1],
                    "ibr_rounds": med[2],
                    "position": med[3],
                    "landmark": med[4],
                }
            )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gtpslam speed estimators", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="episodes per noise level (default 3)")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.5])
    parser.add_argument("--estimators", nargs="+", default=list(DEFAULT))
    parser.add_argument(
        "--driver-variation", action="store_true", help="hidden per-driver objectives, as gtpslam benchmark's"
    )
    args = parser.parse_args(argv)
    from gtpslam_env.benchmark.presets import DRIVER_VARIATION

    rows = measure(args.estimators, args.noise, args.seeds, DRIVER_VARIATION if args.driver_variation else None)
    print(f"medians over {args.seeds} Nash episodes of the default scenario (4 vehicles, K=166)")
    print(f"{'sigma':>6}  {'estimator':<22} {'time [s]':>9} {'LM it':>6} {'rounds':>6} {'veh RMSE':>9} {'lm RMSE':>8}")
    for r in rows:
        print(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<22} {r['wall_time']:>9.3f} {r['lm_iterations']:>6.0f} "
            f"{r['ibr_rounds']:>6.0f} {r['position']:>9.3f} {r['landmark']:>8.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
