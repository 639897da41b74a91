"""The Monte Carlo sweep: plan the experiments, run them on a backend, resume after a crash.

Each finished experiment is written atomically to ``OUT/experiments/<key>.json`` as soon
as it finishes; a rerun of the same command skips every experiment whose file exists, so
an interrupted sweep loses at most the runs in flight and never leaves a partial row.
The tables, the figure and the manifest are rebuilt from those files at the end.

Each experiment file records the :func:`code_fingerprint` of the code that computed it; a
rerun counts the resumed experiments computed by other code (``SweepResult.other_code``),
which ``gtpslam benchmark`` warns about: the spec's fingerprint alone cannot tell a folder
written before a change of the model or an estimator.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.benchmark.experiment import Experiment, crashed_result, experiment_seed, run_experiment
from gtpslam_env.benchmark.presets import DEFAULT_ESTIMATORS, DRIVERS, PRESETS
from gtpslam_env.benchmark.timing import sweep_timing
from gtpslam_env.config import validate_config


class BenchmarkError(ValueError):
    """A bad benchmark request (bad preset, noise level, estimator spec, or output folder)."""


@dataclass(frozen=True)
class BenchmarkSpec:
    """What to sweep. ``estimators`` are specs ``"name"`` or ``"name:key=value,..."`` of any
    registered estimator (:func:`estimators.names`: batch, online or oracle).

    ``covariances``: pass ``covariances=True`` to every estimator that has that option (unless
    its spec sets it), so the rows carry its NEES and the summary its ANEES; off by default
    (covariance recovery costs time; see ``gtpslam speed covariance``).
    """

    noise: tuple[float, ...] = PRESETS["quick"]["noise"]
    runs: int = PRESETS["quick"]["runs"]
    seed: int = 0
    estimators: tuple[str, ...] = DEFAULT_ESTIMATORS
    config: dict[str, Any] = field(default_factory=dict)  # environment overrides (mismatch settings)
    drivers: str = DRIVERS[0]  # agents.play_episode(drivers=...): "open-loop" (default) or "feedback"
    rpe_delta: int = 1  # the step offset of the rows' relative pose error (metrics.rpe)
    covariances: bool = False  # covariances=True to the estimators that take it: NEES/ANEES columns

    def __post_init__(self) -> None:
        if not self.noise:
            raise BenchmarkError("at least one noise level is needed")
        for s in self.noise:
            if not isinstance(s, (int, float)) or isinstance(s, bool) or not s > 0 or s != s:
                raise BenchmarkError(f"noise level {s!r} is invalid: expected a number > 0")
        if isinstance(self.runs, bool) or not isinstance(self.runs, int) or self.runs < 1:
            raise BenchmarkError(f"runs = {self.runs!r} is invalid: expected an integer >= 1")
        if not self.estimators:
            raise BenchmarkError("at least one estimator is needed")
        if "noise_std" in self.config:
            raise BenchmarkError("config must not set 'noise_std': the sweep sets it per level")
        try:
            validate_config(self.config)
        except ValueError as exc:
            raise BenchmarkError(str(exc)) from exc
        labels = [e for e in self.estimators]
        if len(set(labels)) != len(labels):
            raise BenchmarkError(f"estimators {labels} name one spec twice")
        if not isinstance(self.covariances, bool):
            raise BenchmarkError(f"covariances = {self.covariances!r} is invalid: expected True or False")
        if self.drivers not in DRIVERS:
            raise BenchmarkError(f"drivers = {self.drivers!r} is invalid: expected one of {', '.join(DRIVERS)}")
        if isinstance(self.rpe_delta, bool) or not isinstance(self.rpe_delta, int) or self.rpe_delta < 1:
            raise BenchmarkError(f"rpe_delta = {self.rpe_delta!r} is invalid: expected a whole number of steps >= 1")

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> BenchmarkSpec:
        """The preset ``name`` with ``overrides`` (None: the preset's). A ``config`` override is
        merged over the preset's config (its keys win), so presets compose with mismatch settings."""
        if name not in PRESETS:
            raise BenchmarkError(f"unknown preset {name!r}: expected one of {', '.join(PRESETS)}")
        given = {k: v for k, v in overrides.items() if v is not None}
        fields = {**PRESETS[name], **given}
        fields["config"] = {**PRESETS[name].get("config", {}), **given.get("config", {})}
        return cls(**fields)

    def estimator_entries(self) -> tuple[tuple[str, str, dict[str, Any]], ...]:
        """(label, registered name, options) for each spec, checked against the registry."""
        import estimators

        out = []
        for spec in self.estimators:
            try:
                name, options = estimators.parse_spec(spec)
                made = estimators.make(name, **options)  # fail now, not in a worker an hour later
                if self.covariances and "covariances" in getattr(made, "options", {}):
                    options = {"covariances": True, **options}
            except (ValueError, ImportError) as exc:  # ImportError: a built-in whose module is not installed
                raise BenchmarkError(f"estimator spec {spec!r}: {exc}") from exc
            out.append((spec, name, options))
        return tuple(out)

    def fingerprint(self) -> str:
        """A hash of everything that decides the results. The default drivers, RPE offset and
        ``covariances=False`` are left out of it, so folders written before those options
        existed keep their fingerprint."""
        fields = {**asdict(self), "noise": [float(s) for s in self.noise]}
        if fields["drivers"] == DRIVERS[0]:
            del fields["drivers"]
        if fields["rpe_delta"] == 1:
            del fields["rpe_delta"]
        if not fields["covariances"]:
            del fields["covariances"]
        blob = json.dumps(fields, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def experiments(self) -> list[Experiment]:
        entries = self.estimator_entries()
        return [
            Experiment(
                noise_std=float(s),
                run=r,
                seed=experiment_seed(self.seed, s, r),
                config={**self.config, "noise_std": float(s)},
                estimators=entries,
                drivers=self.drivers,
                rpe_delta=self.rpe_delta,
            )
            for s in self.noise
            for r in range(self.runs)
        ]


# --- backends: each yields results as experiments finish ----------------------------


def _serial(experiments: list[Experiment], workers: int, address: str | None) -> Iterator[dict[str, Any]]:
    for exp in experiments:
        yield run_experiment(exp)


# Then fresh worker processes, so no library's slow leak can add up over a long sweep. Measured: a worker's
# resident memory 294.6 MB after its first experiment, 298.2 MB after 48 (flat after the first 6), while a
# restart costs each worker its start-up again (imports, highway-env, the numba cache: 2.5–2.7 CPU-s)
TASKS_PER_WORKER = 500


def _local_pool(experiments: list[Experiment], workers: int, address: str | None) -> Iterator[dict[str, Any]]:
    """A process pool that survives a worker dying (a crash, the OOM killer): the pool is
    restarted, the first unfinished experiment is retried alone, and if it kills its
    worker again it is recorded as failed; the sweep goes on. A fresh pool is started for
    every ``TASKS_PER_WORKER × workers`` experiments."""
    if workers <= 1:
        yield from _serial(experiments, workers, address)
        return
    queue = list(experiments)
    while queue:
        chunk = queue[: TASKS_PER_WORKER * workers]
        finished: set[str] = set()
        try:
            for result in _pool_run(chunk, workers):
                finished.add(result["key"])
                yield result
            queue = queue[len(chunk) :]
            continue
        except BrokenProcessPool:
            queue = [e for e in queue if e.key not in finished]
        head, queue = queue[0], queue[1:]
        try:
            yield next(_pool_run([head], 1))
        except BrokenProcessPool:
            yield crashed_result(head, "the worker process died (killed by the system or crashed) twice")


def _pool_run(experiments: list[Experiment], workers: int) -> Iterator[dict[str, Any]]:
    # spawn: workers start clean (no forked pygame/GTSAM state); results depend on the seeds alone.
    # (max_tasks_per_child is not used: CPython's pool can hang when its workers retire.)
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(experiments)), mp_context=context) as pool:
        futures = [pool.submit(run_experiment, exp) for exp in experiments]
        try:
            for fut in as_completed(futures):
                yield fut.result()
        except BaseException:
            for fut in futures:
                fut.cancel()
            raise


def _ray(experiments: list[Experiment], workers: int, address: str | None) -> Iterator[dict[str, Any]]:
    try:
        import ray
    except ImportError as exc:
        raise BenchmarkError("the ray backend needs Ray: pip install 'gtpslam-env[ray]'") from exc
    started = False
    if not ray.is_initialized():
        kwargs = {"address": address} if address else {"num_cpus": max(workers, 1)}
        ray.init(include_dashboard=False, log_to_driver=False, **kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1)(run_experiment)
        pending = [remote.remote(exp) for exp in experiments]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    finally:
        if started:
            ray.shutdown()


BACKENDS: dict[str, Callable[[list[Experiment], int, str | None], Iterable[dict[str, Any]]]] = {
    "local": _local_pool,
    "ray": _ray,
}


CODE_PACKAGES = ("gtpslam_env", "estimators", "agents")  # the code a row depends on


@lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """A hash of the Python source of :data:`CODE_PACKAGES` (paths and contents), 16 hex digits."""
    import importlib

    digest = hashlib.sha256()
    for name in CODE_PACKAGES:
        root = Path(importlib.import_module(name).__file__).parent
        for path in sorted(root.rglob("*.py")):
            digest.update(f"{name}/{path.relative_to(root).as_posix()}".encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()[:16]


@dataclass(frozen=True)
class SweepResult:
    out: Path
    done: int  # experiments finished in this call
    skipped: int  # experiments found finished from an earlier call
    elapsed: float  # [s]
    records: list[dict[str, Any]]  # every finished experiment, in plan order
    other_code: int = 0  # finished experiments computed by code other than this (code_fingerprint)
    # where the time of the experiments run in this call went (benchmark.timing.sweep_timing)
    timing: dict[str, Any] = field(default_factory=dict)

    @property
    def experiments_per_second(self) -> float:
        return self.done / self.elapsed if self.elapsed > 0 and self.done else float("nan")


def run_sweep(
    spec: BenchmarkSpec,
    out: str | Path,
    *,
    workers: int = 1,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
) -> SweepResult:
    """Run (or resume) the sweep ``spec`` into folder ``out``."""
    if backend not in BACKENDS:
        raise BenchmarkError(f"unknown backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise BenchmarkError(f"workers = {workers!r} is invalid: expected an integer >= 1")
    out = Path(out)
    exp_dir = out / "experiments"
    _claim(out, spec)
    experiments = spec.experiments()
    for stale in exp_dir.glob(".*.tmp") if exp_dir.exists() else ():
        stale.unlink(missing_ok=True)  # a write cut short by a kill: its run is simply redone
    finished = {p.stem for p in exp_dir.glob("*.json")} if exp_dir.exists() else set()
    pending = [e for e in experiments if e.key not in finished]
    skipped = len(experiments) - len(pending)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(experiments), initial=skipped, unit="exp", desc="benchmark", dynamic_ncols=True)
    start = time.perf_counter()
    done = 0
    code = code_fingerprint()
    fresh: list[dict[str, Any]] = []
    try:
        for result in BACKENDS[backend](pending, workers, address):
            result = {**result, "code": code}
            atomic_write_text(exp_dir / f"{result['key']}.json", json.dumps(result, allow_nan=True))
            fresh.append(result)
            done += 1
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - start
    records = [r for exp in experiments if (r := read_record(exp_dir / f"{exp.key}.json", exp)) is not None]
    other = sum(r.get("code") != code for r in records)
    timing = sweep_timing(fresh, elapsed, min(workers, max(len(pending), 1)))
    return SweepResult(
        out=out, done=done, skipped=skipped, elapsed=elapsed, records=records, other_code=other, timing=timing
    )


def _claim(out: Path, spec: BenchmarkSpec) -> None:
    """Mark ``out`` as this spec's folder, or refuse a folder that holds another sweep."""
    stamp = out / "spec.json"
    body = json.dumps({"fingerprint": spec.fingerprint(), "spec": asdict(spec)}, indent=2, default=list)
    if stamp.exists():
        try:
            theirs = json.loads(stamp.read_text()).get("fingerprint")
        except ValueError as exc:
            raise BenchmarkError(f"{stamp} is not valid JSON ({exc}); remove it or pick another --out") from exc
        if theirs != spec.fingerprint():
            raise BenchmarkError(
                f"{out} holds results of a different benchmark (spec {theirs}, this one {spec.fingerprint()}): "
                "pick another --out, or delete the folder to start over"
            )
        return
    if out.exists() and any(out.iterdir()):
        raise BenchmarkError(f"{out} exists and is not a benchmark folder: pick another --out")
    atomic_write_text(stamp, body)


# --- reading a folder back: the report of a partial or finished sweep ----------------


def load_spec(out: str | Path) -> BenchmarkSpec:
    """The :class:`BenchmarkSpec` stored in ``out/spec.json`` (what :func:`run_sweep` wrote),
    checked against the fingerprint stored with it."""
    stamp = Path(out) / "spec.json"
    if not stamp.is_file():
        what = "does not exist" if not Path(out).exists() else "has no spec.json"
        raise BenchmarkError(f"{out} {what}: expected a benchmark folder written by gtpslam benchmark")
    try:
        body = json.loads(stamp.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise BenchmarkError(f"{stamp} is not valid JSON ({exc}): expected the spec of a benchmark") from exc
    if not isinstance(body, dict) or not isinstance(body.get("spec"), dict) or "fingerprint" not in body:
        raise BenchmarkError(f"{stamp} holds no benchmark spec: expected an object with 'fingerprint' and 'spec'")
    fields = dict(body["spec"])
    known = set(BenchmarkSpec.__dataclass_fields__)
    unknown = sorted(set(fields) - known)
    if unknown:
        raise BenchmarkError(f"{stamp}: unknown spec fields {unknown}: expected some of {sorted(known)}")
    for name in ("noise", "estimators"):
        if name in fields:
            if not isinstance(fields[name], list):
                raise BenchmarkError(f"{stamp}: spec {name} = {fields[name]!r}: expected a list")
            fields[name] = tuple(fields[name])
    try:
        spec = BenchmarkSpec(**fields)
    except TypeError as exc:
        raise BenchmarkError(f"{stamp}: {exc}") from exc
    if spec.fingerprint() != body["fingerprint"]:
        raise BenchmarkError(
            f"{stamp}: its spec has fingerprint {spec.fingerprint()}, the file says {body['fingerprint']!r}: "
            "expected the two to agree (was the file edited?)"
        )
    return spec


def read_record(path: Path, exp: Experiment) -> dict[str, Any] | None:
    """The experiment file ``path`` of ``exp`` (None if it does not exist), checked: valid JSON
    holding ``exp``'s key and one row per estimator label of ``exp`` at its σ, run and seed."""
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError) as exc:
        raise BenchmarkError(
            f"{path} is not valid JSON ({exc}): expected a finished experiment; delete it to rerun that experiment"
        ) from exc
    labels = [label for label, _, _ in exp.estimators]
    rows = record.get("rows") if isinstance(record, dict) else None
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise BenchmarkError(f"{path} holds no experiment: expected an object with a list of rows")
    if record.get("key") != exp.key:
        raise BenchmarkError(f"{path} holds experiment {record.get('key')!r}: expected {exp.key!r}")
    for row in rows:
        got = (row.get("noise_std"), row.get("run"), row.get("seed"))
        if got != (exp.noise_std, exp.run, exp.seed):
            raise BenchmarkError(
                f"{path}: a row of σ, run, seed = {got}: "
                f"expected {(exp.noise_std, exp.run, exp.seed)} (a foreign file?)"
            )
    found = [r.get("estimator") for r in rows]
    if sorted(map(str, found)) != sorted(labels):
        raise BenchmarkError(f"{path} has rows of estimators {found}: expected one of each of {labels}")
    return record


@dataclass(frozen=True)
class FolderContents:
    """What :func:`read_folder` found: the finished experiments and what the spec still lacks."""

    spec: BenchmarkSpec
    records: list[dict[str, Any]]  # every finished experiment, in plan order
    planned: int  # experiments of the spec
    missing: list[dict[str, Any]]  # per (σ, estimator) of the spec: noise_std, estimator, planned, finished, missing
    other_code: int  # finished experiments computed by code other than this (code_fingerprint)

    @property
    def partial(self) -> bool:
        return any(m["missing"] for m in self.missing)


def read_folder(out: str | Path, spec: BenchmarkSpec | None = None) -> FolderContents:
    """Read the benchmark folder ``out`` without running anything: its spec (which must equal
    ``spec`` when given) and the experiment files that exist, each checked by :func:`read_record`.
    A file in ``experiments/`` that is not an experiment of the spec is refused; a leftover
    ``.tmp`` (a write cut short) is ignored."""
    out = Path(out)
    stored = load_spec(out)
    if spec is not None and spec.fingerprint() != stored.fingerprint():
        mine, theirs = asdict(spec), asdict(stored)
        diff = "; ".join(
            f"{k}: the folder has {theirs[k]!r}, asked for {mine[k]!r}" for k in mine if mine[k] != theirs[k]
        )
        raise BenchmarkError(f"{out} holds another benchmark than the one asked for ({diff})")
    experiments = stored.experiments()
    exp_dir = out / "experiments"
    files = {p.name for p in exp_dir.iterdir() if not p.name.startswith(".")} if exp_dir.is_dir() else set()
    foreign = sorted(files - {f"{e.key}.json" for e in experiments})
    if foreign:
        raise BenchmarkError(
            f"{exp_dir} holds {len(foreign)} file(s) that are no experiment of its spec (e.g. {foreign[0]!r}): "
            f"expected sigma<σ>_run<r>.json for σ in {list(stored.noise)} and r < {stored.runs}"
        )
    records = [r for e in experiments if (r := read_record(exp_dir / f"{e.key}.json", e)) is not None]
    labels = [label for label, _, _ in experiments[0].estimators]
    done: dict[tuple[float, str], int] = {}
    for rec in records:
        for row in rec["rows"]:
            key = (float(row["noise_std"]), str(row["estimator"]))
            done[key] = done.get(key, 0) + 1
    missing = [
        {
            "noise_std": float(s),
            "estimator": label,
            "planned": stored.runs,
            "finished": done.get((float(s), label), 0),
            "missing": stored.runs - done.get((float(s), label), 0),
        }
        for s in stored.noise
        for label in labels
    ]
    code = code_fingerprint()
    other = sum(r.get("code") != code for r in records)
    return FolderContents(stored, records, len(experiments), missing, other)
