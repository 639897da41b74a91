"""The scorer and the leaderboard: a submission against a dataset's held-back truth.

:func:`score_submission` (``gtpslam score SUBMISSION_DIR --truth DIR``) reads every episode of
the truth part's manifest from the submission (:mod:`~gtpslam_env.datasets.submission`), all of
them before it scores any (a missing episode or a malformed file raises
:class:`~gtpslam_env.datasets.submission.SubmissionError` naming the file and line, and
nothing is scored half), then scores each with the project's metrics
(:mod:`gtpslam_env.metrics`, no alignment):

- ``vehicle_rmse``: position RMSE [m] over every vehicle and the steps it drove
  (:func:`~gtpslam_env.metrics.rmse` ``position``), ``ego_rmse`` the ego's,
  ``heading_rmse`` [rad], ``landmark_rmse`` [m] over the landmarks the ego measured;
- ``rpe``: the relative pose error's translation RMSE [m] over one step
  (:func:`~gtpslam_env.metrics.rpe`, δ = 1);
- with covariances submitted, ``anees_position`` and ``anees_landmark``: the ANEES of the
  episodes' NEES (:func:`~gtpslam_env.metrics.nees`, :func:`~gtpslam_env.metrics.anees`:
  1 if consistent, with its two-sided 95 % χ² bounds).

The row holds, per σ and overall, each metric's mean over the episodes with a 95 %
percentile-bootstrap interval (:data:`gtpslam_env.benchmark.stats.BOOTSTRAP_RESAMPLES`
resamples, seeded: the same submission gets the same row). ``overall`` is the mean over the
noise levels of the per-σ means (each level weighs the same), its interval from resampling
the episodes within each level. The row also lists every episode's values, the dataset's id
and the scorer's versions and code fingerprint. :func:`leaderboard` renders rows as markdown.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from gtpslam_env.atomic import atomic_write_text
from gtpslam_env.datasets.make import DatasetError, load_logs, load_manifest, versions
from gtpslam_env.datasets.submission import Expected, SubmissionError, read_submission

ROW_SCHEMA = "gtpslam-env/leaderboard-row"
ROW_VERSION = 1
METRICS = ("vehicle_rmse", "ego_rmse", "heading_rmse", "landmark_rmse", "rpe")
ANEES_METRICS = ("anees_position", "anees_landmark")


def score_episode(estimate: Any, log: Any) -> dict[str, float]:
    """The metrics of one episode's answer (a :class:`~gtpslam_env.datasets.submission.SubmittedEstimate`
    or an estimate) against its log: :data:`METRICS`, and the NEES values if it has covariances."""
    from gtpslam_env.metrics import nees, rmse, rpe

    r, p = rmse(estimate, log), rpe(estimate, log)
    out = {
        "vehicle_rmse": r["position"],
        "ego_rmse": r["ego_position"],
        "heading_rmse": r["heading"],
        "landmark_rmse": r["landmark"],
        "rpe": p["position"],
    }
    if getattr(estimate, "covariances", None) is not None:
        n = nees(estimate, log)
        out["nees_position"], out["nees_landmark"] = n["position"], n["landmark"]
    return out


def score_submission(
    submission: str | os.PathLike, truth: str | os.PathLike, name: str | None = None
) -> dict[str, Any]:
    """The leaderboard row of the submission folder ``submission`` against the truth part ``truth``
    (a ``test`` split's ``truth/`` folder, its root, or a ``train`` split); see the module doc.

    :class:`SubmissionError` for a submission that does not fit (file and line named),
    :class:`~gtpslam_env.datasets.make.DatasetError` for a truth folder that is not one."""
    from gtpslam_env.benchmark.sweep import code_fingerprint

    submission = Path(submission)
    if not submission.is_dir():
        raise SubmissionError(f"{submission}: no such submission folder")
    manifest = load_manifest(truth, part="truth")
    logs = load_logs(manifest["folder"])
    ids = [e["id"] for e in manifest["episodes"]]
    extra = sorted(p.name for p in submission.iterdir() if p.is_dir() and p.name not in logs)
    if extra:
        raise SubmissionError(
            f"{submission / extra[0]}: not an episode of dataset {manifest['dataset_id']} ({manifest['name']}); "
            f"its episodes are {ids[0]} … {ids[-1]}"
        )
    answers = {}
    for eid in ids:  # read (and check) every answer before scoring any
        log = logs[eid]
        expected = Expected(
            n_vehicles=log.n_vehicles,
            horizon=log.steps,
            dt=log.dt,
            landmark_ids=log.measured_landmarks(),
            finish_steps=log.finish_steps,
        )
        answers[eid] = read_submission(submission / eid, expected)
    per_episode = {eid: score_episode(answers[eid], logs[eid]) for eid in ids}
    sigma_of = {e["id"]: float(e["noise_std"]) for e in manifest["episodes"]}
    levels = sorted(set(sigma_of.values()))
    covariances = all(answers[eid].covariances is not None for eid in ids)
    groups = [[eid for eid in ids if sigma_of[eid] == s] for s in levels]
    per_sigma = {
        f"{s:.4f}": _summary([per_episode[e] for e in g], covariances) for s, g in zip(levels, groups, strict=True)
    }
    return {
        "schema": ROW_SCHEMA,
        "version": ROW_VERSION,
        "submission": name or submission.resolve().name,
        "dataset_id": manifest["dataset_id"],
        "dataset": manifest["name"],
        "scenario": manifest["scenario"],
        "split": manifest["split"],
        "noise_levels": levels,
        "episodes_scored": len(ids),
        "covariances": covariances,
        "per_sigma": per_sigma,
        "overall": _overall([[per_episode[e] for e in g] for g in groups], covariances),
        "episodes": {eid: {"noise_std": sigma_of[eid], **per_episode[eid]} for eid in ids},
        "scorer": {"code": code_fingerprint(), "versions": versions()},
    }


def _interval(groups: list[np.ndarray]) -> dict[str, float]:
    """Mean over the groups of each group's mean, and its stratified percentile-bootstrap interval."""
    from gtpslam_env.benchmark.stats import BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, CONFIDENCE

    groups = [g[np.isfinite(g)] for g in groups]
    if any(g.size == 0 for g in groups):
        nan = float("nan")
        return {"mean": nan, "low": nan, "high": nan, "n": int(sum(g.size for g in groups))}
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = np.zeros(BOOTSTRAP_RESAMPLES)
    for g in groups:
        means += g[rng.integers(0, g.size, size=(BOOTSTRAP_RESAMPLES, g.size))].mean(axis=1)
    means /= len(groups)
    alpha = (1.0 - CONFIDENCE) / 2.0
    low, high = np.quantile(means, [alpha, 1.0 - alpha])
    mean = float(np.mean([g.mean() for g in groups]))
    return {"mean": mean, "low": float(low), "high": float(high), "n": int(sum(g.size for g in groups))}


def _anees(values: list[float]) -> dict[str, float] | None:
    from gtpslam_env.metrics import anees

    a = anees(values)
    return {"value": a.value, "low": a.low, "high": a.high, "runs": a.runs, "inside": a.inside}


def _summary(episodes: list[dict[str, float]], covariances: bool) -> dict[str, Any]:
    return _overall([episodes], covariances)


def _overall(groups: list[list[dict[str, float]]], covariances: bool) -> dict[str, Any]:
    out: dict[str, Any] = {m: _interval([np.array([e[m] for e in g], dtype=float) for g in groups]) for m in METRICS}
    for m in ANEES_METRICS:
        key = "nees_" + m.split("_")[1]
        out[m] = _anees([e[key] for g in groups for e in g]) if covariances else None
    return out


def write_row(row: dict[str, Any], path: str | os.PathLike) -> Path:
    """Write the leaderboard row ``row`` to ``path`` (JSON) atomically."""
    return atomic_write_text(path, json.dumps(row, indent=2, allow_nan=True) + "\n")


def read_row(path: str | os.PathLike) -> dict[str, Any]:
    """The leaderboard row in ``path``; :class:`DatasetError` naming the file if it is not one."""
    path = Path(path)
    try:
        row = json.loads(path.read_text())
    except FileNotFoundError as exc:
        raise DatasetError(f"{path}: no such file") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}:{exc.lineno}: not valid JSON: {exc.msg}") from exc
    if not isinstance(row, dict) or row.get("schema") != ROW_SCHEMA or row.get("version") != ROW_VERSION:
        raise DatasetError(f"{path} is not a leaderboard row of version {ROW_VERSION} (from gtpslam score)")
    for key in ("submission", "dataset_id", "dataset", "per_sigma", "overall", "noise_levels"):
        if key not in row:
            raise DatasetError(f"{path}: the row lacks {key!r}")
    return row


def _cell(v: dict[str, float] | None, digits: int = 3) -> str:
    if v is None:
        return "–"
    if "value" in v:  # an ANEES
        return f"{v['value']:.2f} [{v['low']:.2f}, {v['high']:.2f}]" if v["runs"] else "–"
    if not np.isfinite(v["mean"]):
        return "–"
    return f"{v['mean']:.{digits}f} [{v['low']:.{digits}f}, {v['high']:.{digits}f}]"


def _rank_key(row: dict[str, Any]) -> tuple[bool, float]:
    value = float(row["overall"]["vehicle_rmse"]["mean"])
    return (not np.isfinite(value), value)


def leaderboard(rows: list[dict[str, Any]]) -> str:
    """Markdown tables of leaderboard rows: one per dataset, best overall vehicle RMSE first.

    Columns: the submission, the overall vehicle, ego and landmark RMSE [m], RPE [m], the
    position ANEES (– without covariances), then the vehicle RMSE at each σ; each a mean
    with its 95 % bootstrap interval (ANEES: its χ² bounds)."""
    out = []
    by_dataset: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        by_dataset.setdefault(row["dataset_id"], []).append(row)
    for dataset_id, group in by_dataset.items():
        levels = sorted({float(s) for row in group for s in row["noise_levels"]})
        group = sorted(group, key=_rank_key)
        episodes = group[0].get("episodes_scored", "?")
        out.append(f"### {group[0]['dataset']} (dataset {dataset_id}, {episodes} episodes)\n")
        head = ["#", "submission", "vehicle RMSE [m]", "ego RMSE [m]", "landmark RMSE [m]", "RPE [m]", "ANEES"]
        head += [f"vehicle σ={s:g}" for s in levels]
        out.append("| " + " | ".join(head) + " |")
        out.append("|" + "|".join("---" if i < 2 else "--:" for i in range(len(head))) + "|")
        for rank, row in enumerate(group, start=1):
            o = row["overall"]
            cells = [str(rank), row["submission"], _cell(o["vehicle_rmse"]), _cell(o["ego_rmse"])]
            cells += [_cell(o["landmark_rmse"]), _cell(o["rpe"], 4), _cell(o.get("anees_position"))]
            cells += [_cell(row["per_sigma"].get(f"{s:.4f}", {}).get("vehicle_rmse")) for s in levels]
            out.append("| " + " | ".join(cells) + " |")
        out.append("")
    out.append(
        "Means over the episodes (overall: over the noise levels) with 95 % bootstrap intervals; "
        "ANEES with its 95 % χ² bounds (1 if consistent)."
    )
    return "\n".join(out) + "\n"
