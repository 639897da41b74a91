"""``gtpslam dataset make|estimate|minari``: write a dataset split, answer a public part, write Minari datasets.

- ``gtpslam dataset make --scenario NAME --noise σ... --episodes N --split {train,test} --out DIR``
  (:func:`gtpslam_env.datasets.make_dataset`);
- ``gtpslam dataset estimate PUBLIC --estimator NAME --out SUBMISSION``: run an estimator
  (:func:`estimators.run`) on every problem of a public part (or a train split) and write the
  submission :func:`gtpslam score` reads (:func:`gtpslam_env.datasets.write_submission`);
- ``gtpslam dataset minari --scenario NAME --episodes N --policy nash``
  (:func:`gtpslam_env.datasets.nash_minari.make_minari_datasets`).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from gtpslam_env.cli import config_argument, register


def add_arguments(p: argparse.ArgumentParser) -> None:
    from gtpslam_env.datasets.seeds import SPLITS
    from gtpslam_env.scenarios import SCENARIOS

    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    make = sub.add_parser("make", help="play and write a dataset split (test: a public and a truth part)")
    make.add_argument("--scenario", default="highway", choices=list(SCENARIOS), help="the suite's scenario")
    make.add_argument("--noise", type=float, nargs="+", required=True, metavar="σ", help="the noise levels")
    make.add_argument("--episodes", type=int, required=True, help="episodes per noise level")
    make.add_argument("--split", choices=SPLITS, required=True, help="train (full logs) or test (truth held back)")
    make.add_argument("--out", type=Path, required=True, help="the folder to write (must hold no dataset)")
    make.add_argument("--config", type=config_argument, help="further config overrides (JSON object or file)")
    make.add_argument("--drivers", help="open-loop or feedback (default: the scenario's)")
    make.add_argument("--secret", default="", help="mixed into the seeds; keep it to hold the test truth back")

    est = sub.add_parser("estimate", help="run an estimator on a dataset's problems and write a submission")
    est.add_argument("dataset", type=Path, help="a public part (or a train split / truth part)")
    est.add_argument("--estimator", default="gtp-slam", help="a registered estimator, name:key=value,...")
    est.add_argument("--out", type=Path, required=True, help="the submission folder to write")

    mi = sub.add_parser("minari", help="write Minari datasets of the Nash drivers (the ego's Gymnasium view)")
    mi.add_argument("--scenario", default="highway", help="a scenario of the suite, or 'all'")
    mi.add_argument("--episodes", type=int, default=1000, help="episodes per dataset (default 1000)")
    mi.add_argument("--policy", default="nash", choices=["nash"], help="the expert: the ego's feedback Nash share")
    mi.add_argument("--action-noise", type=float, default=None, help="σ of the noisy variant's actions [rad/s]")
    mi.add_argument("--root", type=Path, help="the Minari datasets folder (default: MINARI_DATASETS_PATH)")
    mi.add_argument("--config", type=config_argument, help="config overrides of the env (JSON object or file)")
    mi.add_argument("--force", action="store_true", help="replace datasets of the same id")


def run(args: argparse.Namespace) -> int:
    return {"make": _make, "estimate": _estimate, "minari": _minari}[args.action](args)


def _fail(message: str) -> int:
    print(f"gtpslam dataset: error: {message}", file=sys.stderr)
    return 2


def _make(args: argparse.Namespace) -> int:
    from gtpslam_env.datasets import DatasetError, make_dataset

    start = time.perf_counter()
    try:
        made = make_dataset(
            args.scenario,
            args.noise,
            args.episodes,
            args.split,
            args.out,
            config=args.config,
            drivers=args.drivers,
            secret=args.secret,
            progress=lambda line: print(f"  {line}", flush=True),
        )
    except DatasetError as exc:
        return _fail(str(exc))
    manifest = next(iter(made.manifests.values()))
    n = len(manifest["episodes"])
    print(
        f"{manifest['name']}: {n} episodes ({args.episodes} per σ at {', '.join(f'{s:g}' for s in args.noise)}), "
        f"dataset {manifest['dataset_id']}, {time.perf_counter() - start:.1f} s"
    )
    for part, folder in made.parts.items():
        what = {
            "full": "episode logs (truth included)",
            "public": "the problems (no truth): publish",
            "truth": "the truth: keep back",
        }
        print(f"  {part}: {folder} ({what[part]})")
    return 0


def _estimate(args: argparse.Namespace) -> int:
    import estimators
    from gtpslam_env.datasets import DatasetError, load_problems, write_submission
    from gtpslam_env.log import LogFormatError

    try:
        estimator = estimators.make(args.estimator)
    except estimators.EstimatorError as exc:
        return _fail(str(exc))
    if getattr(estimator, "reads_truth", False):
        return _fail(f"{args.estimator!r} is an oracle (it reads the true objectives): a dataset's problems hold none")
    try:
        problems = load_problems(args.dataset)
    except (DatasetError, LogFormatError) as exc:
        return _fail(str(exc))
    start = time.perf_counter()
    for eid, problem in problems.items():
        try:
            result = estimators.run(args.estimator, problem)
        except estimators.EstimatorError as exc:
            return _fail(f"{eid}: {exc}")
        write_submission(result.estimate, problem, args.out / eid)
        d = result.estimate.diagnostics
        print(f"  {eid}: converged {d.converged}, {d.wall_time:.2f} s", flush=True)
    print(f"{args.estimator}: {len(problems)} episodes in {args.out} ({time.perf_counter() - start:.1f} s)")
    print(f"  score it: gtpslam score {args.out} --truth TRUTH_DIR")
    return 0


def _minari(args: argparse.Namespace) -> int:
    try:
        from gtpslam_env.datasets.nash_minari import MinariError, make_minari_datasets
    except ImportError as exc:
        return _fail(f"{exc}: install the datasets extra, pip install 'gtpslam-env[datasets]'")
    from gtpslam_env.scenarios import SCENARIOS

    scenarios = list(SCENARIOS) if args.scenario == "all" else [args.scenario]
    for name in scenarios:
        if name not in SCENARIOS:
            return _fail(f"scenario {name!r} is unknown: expected one of {', '.join(SCENARIOS)} or 'all'")
    for name in scenarios:
        try:
            written = make_minari_datasets(
                name,
                args.episodes,
                root=args.root,
                config=args.config,
                action_noise=args.action_noise,
                force=args.force,
                progress=lambda line: print(f"  {line}", flush=True),
            )
        except MinariError as exc:
            return _fail(str(exc))
        for w in written:
            print(
                f"{w.dataset_id}: {w.episodes} episodes, {w.steps} steps, return {w.mean_return:.2f} "
                f"(random {w.ref_min_score:.2f}, expert {w.ref_max_score:.2f}), finish rate {w.finish_rate:.3f}, "
                f"{w.seconds:.1f} s"
            )
    return 0


register("dataset", "write dataset splits, answer their problems, write Minari datasets", add_arguments, run)
