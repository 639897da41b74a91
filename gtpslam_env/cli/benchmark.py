"""``gtpslam benchmark``: run the Monte Carlo benchmark (the paper's comparison) from a preset
(:mod:`gtpslam_env.benchmark.presets`) and the options over it."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from gtpslam_env.cli import config_argument, register


def add_arguments(p: argparse.ArgumentParser) -> None:
    import math

    from gtpslam_env.benchmark.presets import DEFAULT_ESTIMATORS, DRIVER_VARIATION, DRIVERS, PRESETS, SPARSE_SENSING

    p.add_argument(
        "--preset",
        choices=list(PRESETS),
        default=None,
        help="quick (default, ~2 min on 2 cores), paper (20 levels x 50 runs), sparse (the paper's levels and runs, "
        f"inter-vehicle returns only within {SPARSE_SENSING['vehicle_sensing_range']:g} m and a "
        f"{math.degrees(SPARSE_SENSING['vehicle_field_of_view']):.0f}° field of view) or matched (the ego "
        "alone in a world bundle adjustment models exactly, with covariances: the consistency check); "
        "--config, --driver-variation, --known-initial-states and --drivers apply on top",
    )
    from gtpslam_env.scenarios import SCENARIOS

    p.add_argument(
        "--scenario",
        choices=list(SCENARIOS),
        default=None,
        help="the scenario of the suite (gtpslam_env.scenarios; default: the preset's, highway), with its default "
        "drivers unless --drivers says otherwise",
    )
    p.add_argument("--noise", type=float, nargs="+", help="noise levels σ (default: the preset's)")
    p.add_argument("--runs", type=int, help="experiments per noise level (default: the preset's)")
    p.add_argument(
        "--estimators",
        nargs="+",
        default=None,
        help="registered estimators, each with options as name:key=value (default: the preset's, else "
        f"{' '.join(DEFAULT_ESTIMATORS)}); online estimators (estimators.names(kind='online'), e.g. "
        "gtp-slam-online) replay each episode's log step by step and add the filtered RMSE and the per-step "
        "latency to their rows; an oracle (oracle-objectives) is given the true objectives",
    )
    p.add_argument(
        "--covariances",
        action="store_true",
        help="covariances=True to the estimators that take it: NEES per row, ANEES in the summary and "
        "consistency.png (the matched preset sets it)",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="base seed (default 0); each run's seed derives from (seed, σ, run)"
    )
    p.add_argument("--workers", type=int, default=None, help="processes (default: the CPU count)")
    p.add_argument("--backend", choices=("local", "ray"), default=None, help="local process pool (default) or Ray")
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray instance)")
    p.add_argument("--out", type=Path, help="output folder (default: runs/<preset>-<spec hash>)")
    p.add_argument(
        "--driver-variation",
        action="store_true",
        help=f"hidden per-driver variation of the objectives ({DRIVER_VARIATION})",
    )
    p.add_argument("--known-initial-states", choices=("ego", "all"), default=None, help="what an estimator knows")
    p.add_argument("--config", type=config_argument, default=None, help="more environment overrides (JSON)")
    p.add_argument(
        "--drivers",
        choices=DRIVERS,
        default=None,
        help="open-loop: the vehicles replay their Nash plan; feedback: they play feedback Nash strategies on "
        "the true states (agents.play_episode's drivers); default: the scenario's (open-loop on highway)",
    )
    p.add_argument(
        "--rpe-delta",
        type=int,
        default=None,
        metavar="STEPS",
        help="the step offset of the relative pose error columns (metrics.rpe; default 1)",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--report-only",
        action="store_true",
        help="run nothing: write the tables and figures of the --out folder from its finished experiments, "
        "say how many are missing per noise level and estimator; the spec is the folder's (spec flags given "
        "too must match it)",
    )


SPEC_FLAGS = (  # (argparse dest, flag): the options that decide the spec
    ("preset", "--preset"),
    ("scenario", "--scenario"),
    ("noise", "--noise"),
    ("runs", "--runs"),
    ("estimators", "--estimators"),
    ("covariances", "--covariances"),
    ("seed", "--seed"),
    ("driver_variation", "--driver-variation"),
    ("known_initial_states", "--known-initial-states"),
    ("config", "--config"),
    ("drivers", "--drivers"),
    ("rpe_delta", "--rpe-delta"),
)
RUN_FLAGS = (("workers", "--workers"), ("backend", "--backend"), ("address", "--address"))  # how to run


def benchmark_spec(args: argparse.Namespace):
    """The :class:`~gtpslam_env.benchmark.BenchmarkSpec` of parsed ``gtpslam benchmark`` arguments:
    the preset, then ``--scenario``, ``--config``, ``--driver-variation`` and ``--known-initial-states``
    over its config; ``--drivers`` by default the scenario's default drivers."""
    from gtpslam_env.benchmark.presets import DRIVER_VARIATION
    from gtpslam_env.benchmark.sweep import BenchmarkSpec
    from gtpslam_env.scenarios import SCENARIOS

    config = dict(args.config or {})
    if args.scenario is not None:
        config["scenario"] = args.scenario
    drivers = args.drivers
    preset = args.preset or "quick"
    if drivers is None:
        scenario = config.get("scenario") or BenchmarkSpec.preset(preset).config.get("scenario", "highway")
        drivers = SCENARIOS[scenario].drivers if scenario in SCENARIOS else "open-loop"
    if args.driver_variation:
        config.update(DRIVER_VARIATION)
    if args.known_initial_states:
        config["known_initial_states"] = args.known_initial_states
    return BenchmarkSpec.preset(
        preset,
        noise=tuple(args.noise) if args.noise else None,
        runs=args.runs,
        seed=0 if args.seed is None else args.seed,
        estimators=tuple(args.estimators) if args.estimators else None,
        config=config,
        drivers=drivers,
        rpe_delta=args.rpe_delta,
        covariances=True if args.covariances else None,
    )


def _given(args: argparse.Namespace, flags: tuple[tuple[str, str], ...]) -> list[str]:
    """The flags of ``flags`` given on the command line (their defaults are None or False)."""
    return [flag for dest, flag in flags if getattr(args, dest) is not None and getattr(args, dest) is not False]


def report_only(args: argparse.Namespace) -> int:
    """``gtpslam benchmark --report-only``: the outputs of a folder's finished experiments, nothing run."""
    from gtpslam_env.benchmark import report_benchmark
    from gtpslam_env.benchmark.stats import summarise
    from gtpslam_env.benchmark.sweep import BenchmarkError
    from gtpslam_env.benchmark.tables import format_missing, format_summary

    try:
        run_flags = _given(args, RUN_FLAGS)
        if run_flags:
            raise BenchmarkError(
                f"{', '.join(run_flags)}: options of how to run experiments; expected none with --report-only, "
                "which runs none"
            )
        spec = benchmark_spec(args) if _given(args, SPEC_FLAGS) else None
        if args.out is None and spec is None:
            raise BenchmarkError("--report-only needs --out FOLDER (or the spec flags that name the default folder)")
        out = args.out or Path("runs") / f"{args.preset or 'quick'}-{spec.fingerprint()}"
        result = report_benchmark(out, spec)
    except BenchmarkError as exc:
        print(f"gtpslam benchmark: error: {exc}", file=sys.stderr)
        return 2
    contents = result["contents"]
    rows = [row for rec in contents.records for row in rec["rows"]]
    print(
        f"report of {out}: {len(contents.records)} of {contents.planned} experiments finished "
        f"({len(contents.spec.noise)} noise levels x {contents.spec.runs} runs, estimators "
        f"{', '.join(contents.spec.estimators)}); nothing run"
    )
    if rows:
        print(format_summary(summarise(rows)))
    if contents.partial:
        print("partial: the tables cover the finished experiments only; missing:")
        print(format_missing(contents.missing))
    if contents.other_code:
        print(
            f"warning: {contents.other_code} of the experiments were computed by other code than this "
            "(gtpslam_env, estimators, agents changed since)",
            file=sys.stderr,
        )
    for name, path in result["paths"].items():
        print(f"  {name}: {path}")
    return 0


def run(args: argparse.Namespace) -> int:
    import os

    if args.report_only:
        return report_only(args)

    from gtpslam_env.benchmark import run_benchmark
    from gtpslam_env.benchmark.sweep import BenchmarkError
    from gtpslam_env.benchmark.tables import format_summary
    from gtpslam_env.benchmark.timing import format_timing

    try:
        spec = benchmark_spec(args)
        out = args.out or Path("runs") / f"{args.preset or 'quick'}-{spec.fingerprint()}"
        workers = args.workers or os.cpu_count() or 1
        backend = args.backend or "local"
        n = len(spec.noise) * spec.runs
        print(
            f"benchmark: {len(spec.noise)} noise levels x {spec.runs} runs = {n} experiments, "
            f"estimators {', '.join(spec.estimators)}, drivers {spec.drivers}, "
            f"{workers} workers ({backend}) -> {out}"
        )
        result = run_benchmark(
            spec, out, workers=workers, backend=backend, address=args.address, progress=not args.no_progress
        )
    except BenchmarkError as exc:
        print(f"gtpslam benchmark: error: {exc}", file=sys.stderr)
        return 2
    timing = result["timing"]
    rows = [row for rec in result["result"].records for row in rec["rows"]]
    print(format_summary(result["summary"]))
    rate = timing["experiments_per_s"]
    print(
        f"{timing['experiments_run']} experiments run, {timing['experiments_resumed']} resumed, "
        f"in {timing['elapsed_s']:.1f} s ({rate:.2f} experiments/s)"
    )
    print(format_timing(timing["sweep"], timing["outputs_s"]))
    failed = sum(r["status"] == "failed" for r in rows)
    if failed:
        print(f"{failed} estimator runs failed: see the error column of {result['paths']['results']}")
    if timing.get("experiments_from_other_code"):
        print(
            f"warning: {timing['experiments_from_other_code']} of the resumed experiments were computed by other "
            f"code than this (gtpslam_env, estimators, agents changed since): delete {Path(out) / 'experiments'} "
            "to recompute them, or pick another --out",
            file=sys.stderr,
        )
    for name, path in result["paths"].items():
        print(f"  {name}: {path}")
    return 0


register("benchmark", "run the Monte Carlo benchmark (the paper's comparison)", add_arguments, run)
