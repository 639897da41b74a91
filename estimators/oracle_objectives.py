"""ORACLE: ``oracle-objectives``, GTP-SLAM told the drivers' TRUE objectives.

A benchmark row, not an estimator one can deploy: it reads the ground truth. Its problem
is :meth:`gtpslam_env.log.EpisodeLog.oracle_problem` — the ordinary problem (the observer's
measurements, the initial-state knowledge, the told dynamics σ) with every driver's lane
targets and σ_lane, σ_heading, σ_control replaced by the true ones — which the benchmark
hands only to estimators flagged ``reads_truth = True``. It is the one estimator allowed to
read the truth, never a default and never a plugin example. It bounds what inferring the
objectives (``gtp-slam-inverse``) can gain over GTP-SLAM told the nominal objectives.

Given an ordinary problem (``problem.objectives == "nominal"``) it raises
:class:`~estimators.base.EstimatorError`: it never silently runs as plain GTP-SLAM.
"""

from __future__ import annotations

from dataclasses import replace
from typing import ClassVar

from estimators.base import Estimate, EstimatorError, check_problem
from estimators.gtp_slam import GTPSLAM
from gtpslam_env.problem import Problem


class OracleObjectives(GTPSLAM):
    """ORACLE (reads the truth): GTP-SLAM on :meth:`EpisodeLog.oracle_problem` (the drivers' true
    objectives). Options: GTP-SLAM's. Diagnostics are GTP-SLAM's; ``extra["oracle"]`` is True."""

    name = "oracle-objectives"
    reads_truth: ClassVar[bool] = True  # the benchmark gives it EpisodeLog.oracle_problem()

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        if problem.objectives != "true":
            raise EstimatorError(
                f"estimator {self.name!r} is an oracle: it needs EpisodeLog.oracle_problem() (objectives 'true'), "
                f"got a problem with objectives {problem.objectives!r}"
            )
        est = super().estimate(problem)
        extra = {**est.diagnostics.extra, "oracle": True}
        return replace(est, diagnostics=replace(est.diagnostics, extra=extra))
