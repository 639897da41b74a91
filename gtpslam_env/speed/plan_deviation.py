"""The plan-deviation model's cost: per-run CPU time of ``gtp-slam:model=plan-deviation`` against
``gtp-slam`` on the same episodes, in the worlds where it costs most (issue 22).

    python -m gtpslam_env.cli speed plan-deviation [--cases feedback sparse overtaking] [--runs 3]
        [--estimators gtp-slam gtp-slam:model=plan-deviation] [--profile FILE] [--csv FILE]

Cases (each a benchmark sweep's world, its episodes the benchmark's: run ``r`` at σ is
:func:`gtpslam_env.benchmark.experiment.experiment_seed` ``(0, σ, r)``, the same episode as in the
committed folders of ``examples/plan_deviation/``):

- ``feedback``: the default world with feedback drivers, σ 0.05 and 0.5 (``consistency-feedback20-law``);
- ``sparse``: the sparse-sensing preset (open-loop drivers), σ 0.1 and 0.5 (``sparse20``);
- ``overtaking``: the ``overtaking`` scenario (feedback drivers, 8 vehicles), σ 0.3 and 0.5
  (``overtaking-law``).

Each row is one (case, σ, run, estimator): the process time of :func:`estimators.run` (GTSAM runs
single-threaded: under load the steadier figure), the wall time, the vehicle and landmark RMSE and
the plan-deviation diagnostics (flag passes, re-linearised steps, start passes). ``--runs-of``
picks run indices (``--runs-of 8 12``) instead of the first ``--runs``. ``--profile FILE`` writes a
cProfile (process time) of every plan-deviation estimate (``pstats`` format) and prints its top functions. The
script runs against whichever tree is imported, so the same file measures another checkout:
``cd OTHER && python /path/to/gtpslam_env/speed/plan_deviation.py ...``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np

CASES = {
    # name: (config, drivers, default σ)
    "feedback": ({}, "feedback", (0.05, 0.5)),
    "sparse": ({"vehicle_sensing_range": 15.0, "vehicle_field_of_view": 2.0943951023931953}, "open-loop", (0.1, 0.5)),
    "overtaking": ({"scenario": "overtaking"}, "feedback", (0.3, 0.5)),
}
DEFAULT_ESTIMATORS = ("gtp-slam", "gtp-slam:model=plan-deviation")


def measure(
    cases: Sequence[str],
    runs: Sequence[int],
    specs: Sequence[str],
    noise: Sequence[float] | None = None,
    profile=None,
) -> list[dict]:
    """One row per (case, σ, run, estimator) (module docstring). ``noise``: σ for every case
    (default each case's own). ``profile``: a :class:`cProfile.Profile` enabled around the
    plan-deviation estimates only."""
    import agents
    import estimators
    from gtpslam_env.benchmark.experiment import experiment_seed
    from gtpslam_env.metrics import rmse

    rows = []
    for case in cases:
        config, drivers, sigmas = CASES[case]
        for sigma in noise or sigmas:
            for run in runs:
                seed = experiment_seed(0, float(sigma), int(run))
                log = agents.play_episode(config={**config, "noise_std": float(sigma)}, seed=seed, drivers=drivers)
                for spec in specs:
                    est = estimators.make(spec)
                    pd = "plan-deviation" in spec
                    if profile is not None and pd:
                        profile.enable()
                    c0, w0 = time.process_time(), time.perf_counter()
                    e = estimators.run(est, log).estimate
                    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
                    if profile is not None and pd:
                        profile.disable()
                    m = rmse(e, log)
                    x = e.diagnostics.extra
                    rows.append(
                        {
                            "case": case,
                            "noise_std": float(sigma),
                            "run": int(run),
                            "seed": seed,
                            "estimator": spec,
                            "cpu_time": cpu,
                            "wall_time": wall,
                            "position": float(m["position"]),
                            "landmark": float(m["landmark"]),
                            "converged": bool(e.diagnostics.converged),
                            "lm_iterations": int(e.diagnostics.lm_iterations),
                            "flag_passes": x.get("flag_passes", ""),
                            "relinearised_steps": len(x["relinearised_steps"]) if "relinearised_steps" in x else "",
                            "uncertain_steps": len(x["uncertain_steps"]) if "uncertain_steps" in x else "",
                            "start_passes": len(x["start_moves"]) if "start_moves" in x else "",
                        }
                    )
                    print(_format(rows[-1]), flush=True)
    return rows


HEADER = (
    f"{'case':<10} {'sigma':>5} {'run':>3} {'estimator':<31} {'CPU [s]':>8} {'wall [s]':>8} "
    f"{'veh RMSE':>10} {'lm RMSE':>10} {'conv':>4} {'LM it':>5} {'flag':>4} {'relin':>5} {'unc':>4} {'start':>5}"
)


def _format(r: dict) -> str:
    return (
        f"{r['case']:<10} {r['noise_std']:>5.2f} {r['run']:>3} {r['estimator']:<31} {r['cpu_time']:>8.2f} "
        f"{r['wall_time']:>8.2f} {r['position']:>10.6f} {r['landmark']:>10.6f} {'y' if r['converged'] else 'n':>4} "
        f"{r['lm_iterations']:>5} {r['flag_passes']!s:>4} {r['relinearised_steps']!s:>5} {r['uncertain_steps']!s:>4} "
        f"{r['start_passes']!s:>5}"
    )


def ratios(rows: Sequence[dict], model: str, yardstick: str) -> list[str]:
    """Per (case, σ): the median and largest per-run CPU ratio of ``model`` to ``yardstick``."""
    out = []
    keys = sorted({(r["case"], r["noise_std"]) for r in rows})
    for case, sigma in keys:
        by = {(r["run"], r["estimator"]): r["cpu_time"] for r in rows if r["case"] == case and r["noise_std"] == sigma}
        q = [by[run, model] / by[run, yardstick] for run, e in by if e == model and (run, yardstick) in by]
        if q:
            out.append(
                f"{case:<10} {sigma:>5.2f}  {model} / {yardstick} CPU: median {np.median(q):.2f}x, "
                f"max {max(q):.2f}x ({len(q)} runs)"
            )
    return out


def write_csv(path: str, rows: Sequence[dict]) -> None:
    """``rows`` (of :func:`measure`) to a CSV file at ``path``, written atomically."""
    import csv
    import io

    from gtpslam_env.atomic import atomic_write_text

    out = io.StringIO()
    writer = csv.DictWriter(out, fieldnames=list(rows[0]) if rows else [])
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, out.getvalue())


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gtpslam speed plan-deviation", description=__doc__.splitlines()[0])
    parser.add_argument("--cases", nargs="+", choices=sorted(CASES), default=list(CASES))
    parser.add_argument("--runs", type=int, default=3, help="the first RUNS runs of each σ (default 3)")
    parser.add_argument("--runs-of", type=int, nargs="+", default=None, help="these run indices instead")
    parser.add_argument("--noise", type=float, nargs="+", default=None, help="σ for every case (default its own)")
    parser.add_argument("--estimators", nargs="+", default=list(DEFAULT_ESTIMATORS))
    parser.add_argument("--profile", default=None, help="write a cProfile of the plan-deviation estimates here")
    parser.add_argument("--csv", default=None, help="also write the rows to this CSV file")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error(f"--runs must be >= 1, got {args.runs}")
    runs = args.runs_of if args.runs_of is not None else list(range(args.runs))
    profile = None
    if args.profile:
        import cProfile

        profile = cProfile.Profile(time.process_time)  # CPU time: the machine may be loaded
    print(HEADER, flush=True)
    rows = measure(args.cases, runs, args.estimators, args.noise, profile)
    model = next((s for s in args.estimators if "plan-deviation" in s), None)
    yardstick = next((s for s in args.estimators if "plan-deviation" not in s), None)
    if model and yardstick:
        print("\n".join(ratios(rows, model, yardstick)))
    if args.csv:
        write_csv(args.csv, rows)
    if profile is not None:
        import pstats

        profile.dump_stats(args.profile)
        pstats.Stats(args.profile).sort_stats("cumulative").print_stats(30)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
