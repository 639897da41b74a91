"""The one way to run an estimator: :func:`run` (``estimators.run``).

It takes every kind the registry holds (:mod:`estimators.registry`): a batch estimator
estimates the episode's problem; an online one replays it step by step
(:class:`~estimators.online.OnlineDriver`); an oracle (an estimator with
``reads_truth = True``, e.g. ``oracle-objectives``) is handed
:meth:`~gtpslam_env.log.EpisodeLog.oracle_problem` and its estimate says so
(``diagnostics.extra["reads_truth"] = True``, :attr:`Run.reads_truth`). The command line,
the benchmark, the speed scripts and the environments all run estimators through it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, is_dataclass, replace
from typing import Any

from estimators.base import Estimate, EstimatorError
from estimators.online import OnlineDriver, OnlineRun, OnlineStart, StepReturns
from estimators.registry import Kind, kind_of_object, make
from gtpslam_env.log import EpisodeLog
from gtpslam_env.problem import Problem


@dataclass(frozen=True)
class Run:
    """What :func:`run` returns.

    ``estimate``: the estimate of the problem (for an online estimator its final estimate,
    a batch :class:`~estimators.base.Estimate`); ``name``/``options``: the estimator's;
    ``kind``: ``"batch"`` or ``"online"``; ``reads_truth``: whether it was handed the oracle
    problem (the truth's objectives); ``online``: an online estimator's
    :class:`~estimators.online.OnlineRun` (the filtered trajectory, each update's latency),
    None for a batch one.
    """

    estimate: Estimate
    name: str
    options: Mapping[str, Any]
    kind: Kind
    reads_truth: bool
    online: OnlineRun | None = None


def run(spec: Any, log: EpisodeLog | Problem, *, observer: int | None = None) -> Run:
    """Run the estimator ``spec`` on ``log``.

    ``spec``: a registered name, ``"name:key=value,..."`` (as ``gtpslam estimate --estimator``
    takes it, :func:`~estimators.registry.parse_spec`), or an estimator object (batch or
    online; an online object is started afresh). ``log``: an
    :class:`~gtpslam_env.log.EpisodeLog`, whose ``problem(observer)`` the estimator is given
    (``oracle_problem(observer)`` if it ``reads_truth``; an online estimator starts with what
    the environments tell it at reset: the objectives of the configured horizon, from the
    scenario of the log's config and seed, so an episode run with ``config["online_estimator"]``
    ends with this estimate), or a :class:`~gtpslam_env.problem.Problem`, used as it is (an
    online estimator then starts with the problem's own objectives; ``observer`` must be None).

    :class:`~estimators.base.EstimatorError` for an unknown name, a bad option, or an answer
    whose states, controls or landmarks do not fit the problem (covariances that do not are
    left to :func:`gtpslam_env.metrics.nees`, which says why it cannot score them).
    """
    estimator = make(spec) if isinstance(spec, str) else spec
    kind = kind_of_object(estimator)
    reads_truth = bool(getattr(estimator, "reads_truth", False))
    if isinstance(log, EpisodeLog):
        problem = log.oracle_problem(observer) if reads_truth else log.problem(observer)
    elif isinstance(log, Problem):
        if observer is not None:
            raise EstimatorError(f"observer = {observer!r} is given with a Problem: the problem has its own observer")
        problem = log
    else:
        raise EstimatorError(f"run() takes an EpisodeLog or a Problem, got {type(log).__name__}")
    online = None
    if kind == "online":
        online = _replay(estimator, log, problem)
        estimate = online.estimate
    else:
        estimate = estimator.estimate(problem)
        if not isinstance(estimate, Estimate):
            got = type(estimate).__name__
            raise EstimatorError(f"estimator {_name(estimator)!r} returned a {got}, expected an Estimate")
        replace(estimate, covariances=None).check(problem)  # the covariances are metrics.nees's to judge
    if reads_truth and is_dataclass(estimate.diagnostics):
        extra = {**estimate.diagnostics.extra, "reads_truth": True}
        estimate = replace(estimate, diagnostics=replace(estimate.diagnostics, extra=extra))
        if online is not None:
            online = replace(online, estimate=estimate)
    return Run(
        estimate=estimate,
        name=_name(estimator),
        options=dict(getattr(estimator, "options", {}) or {}),
        kind=kind,
        reads_truth=reads_truth,
        online=online,
    )


def _name(estimator: Any) -> str:
    return str(getattr(estimator, "name", type(estimator).__name__))


def _replay(estimator: Any, log: EpisodeLog | Problem, problem: Problem) -> OnlineRun:
    """Feed ``problem``'s returns step by step to ``estimator`` (started as the environments start it)."""
    scenario = None
    if isinstance(log, EpisodeLog) and log.seed is not None:
        from gtpslam_env.scenario import make_scenario

        # the episode's scenario, rebuilt from the log's config and seed: the objectives of the whole
        # configured horizon, as the environments tell them at reset (an episode may end early)
        scenario = make_scenario(log.config, log.seed)
    driver = OnlineDriver(estimator, OnlineStart.of_problem(problem, scenario))
    for k in range(problem.horizon + 1):
        driver.update(StepReturns.of_problem(problem, k))
    return driver.result(problem)
