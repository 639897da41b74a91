"""Covariance recovery speed: the time ``covariances=True`` adds to an estimate, against the
estimate's own time, for bundle-adjustment, potential and gtp-slam on Nash episodes of the
default scenario.

    python -m gtpslam_env speed covariance [--seeds 3] [--noise 0.05 0.5] [--repeats 3]

Per estimate: ``time`` is the estimate's own wall time with the default path
(``covariances=False``, what every benchmark row reports); ``recovery`` is
``diagnostics.extra["covariance_time"]`` of the same estimate with ``covariances=True``
(linearising at the estimate, one sparse elimination into a Bayes tree, a marginal per
variable, the rotation into the world frame; :mod:`gtpslam_env.solver.covariance`), and
``total`` that call's whole wall time. Each figure is the smallest of ``--repeats`` calls
(the machine is shared), then the median over the episodes. Target: recovery under half
the estimate's own time.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

DEFAULT = ("bundle-adjustment", "potential", "gtp-slam")


def _best(est, problem, repeats: int) -> tuple[float, float, float]:
    """(own wall time, covariance time, whole call) of ``est`` on ``problem`` (:func:`estimators.run`):
    minima over ``repeats``."""
    import estimators

    own, cov, call = [], [], []
    for _ in range(repeats):
        start = time.perf_counter()
        e = estimators.run(est, problem).estimate
        call.append(time.perf_counter() - start)
        own.append(e.diagnostics.wall_time)
        cov.append(float(e.diagnostics.extra.get("covariance_time", float("nan"))))
    return min(own), min(cov), min(call)


def measure(specs: Sequence[str], noise: Sequence[float], seeds: int, repeats: int) -> list[dict[str, float | str]]:
    """One row per (σ, estimator): medians over ``seeds`` episodes of the best of ``repeats`` calls."""
    import agents
    import estimators

    rows = []
    for sigma in noise:
        problems = [agents.play_episode(config={"noise_std": sigma}, seed=s).problem() for s in range(seeds)]
        for spec in specs:
            plain = estimators.make(spec, covariances=False)
            with_cov = estimators.make(spec, covariances=True)
            estimators.run(with_cov, problems[0])  # warm-up (imports, caches)
            runs = []
            for problem in problems:
                own, _, plain_call = _best(plain, problem, repeats)
                _, cov, cov_call = _best(with_cov, problem, repeats)
                runs.append((own, plain_call, cov, cov_call))
            med = np.median(np.array(runs), axis=0)
            rows.append(
                {
                    "noise_std": sigma,
                    "estimator": spec,
                    "time": med[0],
                    "call": med[1],
                    "recovery": med[2],
                    "total": med[3],
                    "ratio": med[2] / med[0],
                }
            )
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gtpslam speed covariance", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="episodes per noise level (default 3)")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.5])
    parser.add_argument("--repeats", type=int, default=3, help="calls per episode; the fastest counts (default 3)")
    parser.add_argument("--estimators", nargs="+", default=list(DEFAULT))
    args = parser.parse_args(argv)
    rows = measure(args.estimators, args.noise, args.seeds, args.repeats)
    print(
        f"medians over {args.seeds} Nash episodes of the default scenario (4 vehicles, K=166), "
        f"best of {args.repeats} calls each"
    )
    print(
        f"{'sigma':>6}  {'estimator':<22} {'estimate [s]':>12} {'recovery [s]':>12} {'recovery/estimate':>17} "
        f"{'call with cov. [s]':>18}"
    )
    for r in rows:
        print(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<22} {r['time']:>12.3f} {r['recovery']:>12.3f} "
            f"{r['ratio']:>17.2f} {r['total']:>18.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
