"""Where a sweep's time went: the figures ``gtpslam benchmark`` prints after its summary.

Each experiment record carries its own timing (:func:`~gtpslam_env.benchmark.experiment.run_experiment`:
``episode_time``, ``total_time``, ``cpu_time``, ``start_time``) and each row the estimator's
``wall_time``. :func:`sweep_timing` sums those of the experiments a call ran into

- the **core-seconds an experiment**: the workers' CPU time over the experiments, the figure that
  does not depend on how many cores the machine lends the sweep (the 60 s quick preset on
  2 cores needs 0.86 of them an experiment, warm-up and idle time included);
- the **phases** (mean wall seconds an experiment, in the workers): the worker start-up
  (:func:`~gtpslam_env.benchmark.experiment.warm_up`, once per worker process), the episode,
  each estimator, and the rest of the call (metrics, start errors, the row dicts);
- the **occupancy**: the experiments' summed wall time over ``workers × elapsed``; what is
  missing is the pool's start, the transfer of tasks and results, the parent's record writes
  and the workers left idle at the end of a pool's queue.

Records written by code older than these fields count as zero in the phases they lack.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

START = "worker start-up"
EPISODE = "episode"
REST = "metrics and rows"


def sweep_timing(records: Iterable[dict[str, Any]], elapsed: float, workers: int) -> dict[str, Any]:
    """The timing of the experiment records ``records`` run in ``elapsed`` seconds on ``workers``
    workers: ``experiments``, ``cpu_s`` (summed), ``core_s_per_experiment``, ``busy_s`` (the records'
    summed ``total_time``), ``occupancy`` (``busy_s / (workers · elapsed)``) and ``phases``: a dict
    phase → mean wall seconds an experiment (start-up, episode, each estimator label in row order,
    the rest). NaN where nothing ran."""
    records = list(records)
    n = len(records)
    sums: dict[str, float] = {START: 0.0, EPISODE: 0.0}
    cpu = busy = 0.0
    for rec in records:
        sums[START] += float(rec.get("start_time", 0.0))
        sums[EPISODE] += float(rec.get("episode_time", 0.0))
        estimators = 0.0
        for row in rec.get("rows", ()):
            t = float(row.get("wall_time", math.nan))
            t = 0.0 if math.isnan(t) else t  # a failed row has no time of its own
            sums[str(row["estimator"])] = sums.get(str(row["estimator"]), 0.0) + t
            estimators += t
        total = float(rec.get("total_time", 0.0))
        claimed = float(rec.get("start_time", 0.0)) + float(rec.get("episode_time", 0.0)) + estimators
        sums[REST] = sums.get(REST, 0.0) + max(total - claimed, 0.0)
        busy += total
        cpu += float(rec.get("cpu_time", 0.0))
    sums[REST] = sums.pop(REST, 0.0)  # last
    capacity = workers * elapsed
    return {
        "experiments": n,
        "elapsed_s": float(elapsed),
        "workers": int(workers),
        "cpu_s": cpu,
        "core_s_per_experiment": cpu / n if n else math.nan,
        "busy_s": busy,
        "occupancy": busy / capacity if n and capacity > 0 else math.nan,
        "phases": {k: v / n if n else math.nan for k, v in sums.items()},
    }


def format_timing(timing: dict[str, Any], summary_s: float | None = None) -> str:
    """The lines ``gtpslam benchmark`` prints: core-s an experiment, occupancy, the phases
    (and ``summary_s``, the tables' and figures' time, when given)."""
    n = timing["experiments"]
    if not n:
        return "time: no experiment run in this call"
    lines = [
        f"time: {timing['cpu_s']:.1f} CPU-s in the workers, {timing['core_s_per_experiment']:.2f} core-s an "
        f"experiment; the {timing['workers']} worker(s) busy {100 * timing['occupancy']:.0f} % of "
        f"{timing['elapsed_s']:.1f} s"
    ]
    phases = ", ".join(f"{k} {v:.3f}" for k, v in timing["phases"].items())
    lines.append(f"  an experiment's wall time [s] (mean of {n}): {phases}")
    if summary_s is not None:
        lines.append(f"  tables, intervals and figures: {summary_s:.1f} s")
    return "\n".join(lines)
