"""Estimator speed: wall time, LM iterations and IBR rounds of each estimator on Nash
episodes of the default scenario at σ = 0.05 and σ = 0.5 (with their RMSE, for context).

    python -m gtpslam_env.speed.estimators [--seeds 3] [--repeats 1] [--estimators gtp-slam potential ...] [--phases]

With ``--repeats R`` every estimator runs R times on every episode, the estimators taking
turns, and each episode's fastest time counts (on a shared machine the load changes within a
run; the fastest of a few is the steadiest figure of each estimator's own cost). The CPU
column is the process time of the same calls (GTSAM runs single-threaded here: unloaded it
equals the wall time; under load it is the steadier of the two).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

DEFAULT = ("gtp-slam", "potential", "bundle-adjustment", "prediction", "gtp-slam:init=cold")


def measure(
    specs: Sequence[str], noise: Sequence[float], seeds: int, config: dict | None = None, repeats: int = 1
) -> list[dict[str, float | str]]:
    """One row per (σ, estimator): medians over ``seeds`` episodes (``config`` on top of the
    default scenario) of each episode's fastest of ``repeats`` wall times, each run with
    :func:`estimators.run` (an oracle is given the log's oracle problem, as in the benchmark).
    ``phases``: for an estimator that reports ``diagnostics.extra["phase_times"]`` (``gtp-slam``,
    ``potential``), the median wall seconds of each phase over every run; else empty."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    import agents
    import estimators
    from gtpslam_env.metrics import rmse

    built = [(spec, estimators.make(spec)) for spec in specs]
    rows = []
    for sigma in noise:
        logs = [agents.play_episode(config={**(config or {}), "noise_std": sigma}, seed=s) for s in range(seeds)]
        for _, est in built:
            estimators.run(est, logs[0])  # warm-up (imports, caches)
        runs: dict[str, list[tuple]] = {}
        phases: dict[str, list[dict]] = {spec: [] for spec, _ in built}
        fastest: dict[tuple[str, int], float] = {}
        cpu: dict[tuple[str, int], float] = {}
        for _ in range(repeats):
            for spec, est in built:
                runs[spec] = []
                for s, log in enumerate(logs):
                    c0 = time.process_time()
                    e = estimators.run(est, log).estimate
                    cpu[spec, s] = min(cpu.get((spec, s), float("inf")), time.process_time() - c0)
                    m = rmse(e, log)
                    d = e.diagnostics
                    fastest[spec, s] = min(fastest.get((spec, s), float("inf")), d.wall_time)
                    runs[spec].append((d.lm_iterations, d.ibr_rounds, m["position"], m["landmark"]))
                    if d.extra.get("phase_times"):
                        phases[spec].append(d.extra["phase_times"])
        for spec, _ in built:
            med = np.median(np.array(runs[spec]), axis=0)
            rows.append(
                {
                    "noise_std": sigma,
                    "estimator": spec,
                    "wall_time": float(np.median([fastest[spec, s] for s in range(len(logs))])),
                    "cpu_time": float(np.median([cpu[spec, s] for s in range(len(logs))])),
                    "lm_iterations": med[0],
                    "ibr_rounds": med[1],
                    "position": med[2],
                    "landmark": med[3],
                    "phases": {
                        k: float(np.median([p.get(k, 0.0) for p in phases[spec]])) for k in _phase_names(phases[spec])
                    },
                }
            )
    return rows


def ratio_to(rows: Sequence[dict], reference: str = "bundle-adjustment") -> list[float]:
    """Per row, its CPU time over ``reference``'s at the same σ (NaN where ``reference`` did not run)."""
    ref = {r["noise_std"]: r["cpu_time"] for r in rows if r["estimator"] == reference}
    return [r["cpu_time"] / ref[r["noise_std"]] if ref.get(r["noise_std"]) else float("nan") for r in rows]


def _phase_names(phase_times: list[dict]) -> list[str]:
    names: list[str] = []
    for p in phase_times:
        names += [k for k in p if k not in names]
    return names


def _width(rows: Sequence[dict]) -> int:
    return max([22] + [len(r["estimator"]) for r in rows])


def format_phases(rows: Sequence[dict]) -> str:
    """Where the time goes: per (σ, estimator) with phases, each phase's median wall time and share."""
    lines = []
    for r in rows:
        if r.get("phases"):
            total = sum(r["phases"].values())
            cells = ", ".join(f"{k} {v:.3f} s ({v / total:.0%})" for k, v in r["phases"].items())
            lines.append(f"{r['noise_std']:>6.2f}  {r['estimator']:<{_width(rows)}} {cells}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gtpslam speed estimators", description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3, help="episodes per noise level (default 3)")
    parser.add_argument("--noise", type=float, nargs="+", default=[0.05, 0.5])
    parser.add_argument("--estimators", nargs="+", default=list(DEFAULT))
    parser.add_argument("--repeats", type=int, default=1, help="runs per episode, the fastest counts (default 1)")
    parser.add_argument(
        "--driver-variation", action="store_true", help="hidden per-driver objectives, as gtpslam benchmark's"
    )
    parser.add_argument(
        "--phases", action="store_true", help="also print where gtp-slam's and potential's time goes, per phase"
    )
    args = parser.parse_args(argv)
    from gtpslam_env.benchmark.presets import DRIVER_VARIATION

    config = DRIVER_VARIATION if args.driver_variation else None
    rows = measure(args.estimators, args.noise, args.seeds, config, args.repeats)
    fastest = f", each the fastest of {args.repeats} runs" if args.repeats > 1 else ""
    print(f"medians over {args.seeds} Nash episodes of the default scenario (4 vehicles, K=166){fastest}")
    w = _width(rows)
    print(
        f"{'sigma':>6}  {'estimator':<{w}} {'time [s]':>9} {'CPU [s]':>8} {'× BA':>6} {'LM it':>6} {'rounds':>6} "
        f"{'veh RMSE':>9} {'lm RMSE':>8}"
    )
    for r, ratio in zip(rows, ratio_to(rows), strict=True):
        print(
            f"{r['noise_std']:>6.2f}  {r['estimator']:<{w}} {r['wall_time']:>9.3f} {r['cpu_time']:>8.3f} "
            f"{ratio:>6.2f} {r['lm_iterations']:>6.0f} {r['ibr_rounds']:>6.0f} {r['position']:>9.3f} "
            f"{r['landmark']:>8.3f}"
        )
    print("× BA: CPU time over bundle-adjustment's at the same σ (nan without it)")
    if args.phases and any(r["phases"] for r in rows):
        print("phases (median wall time of every run; the seed prediction and its gradient, the first joint solve,")
        print("the rest of the start fixed point (the Newton start loop, the default: the whole loop), the certificate")
        print("of the joint minimiser (the linearised one with Newton, IBR's round with start_method=fixed-point):")
        print(format_phases(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
