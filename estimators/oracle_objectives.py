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

from dataclasses import dataclass, replace
from typing import ClassVar, Literal

from estimators.base import Estimate, EstimatorError, check_problem
from estimators.gtp_slam import GTPSLAM, GTPSLAMOptions
from gtpslam_env.log import Problem


@dataclass(frozen=True)
class OracleObjectivesOptions(GTPSLAMOptions):
    # whose true objectives it is told: every driver's ("all"), or the non-ego drivers' ("others",
    # the ego told its nominal one: the bound for inferring the non-ego objectives alone)
    players: Literal["all", "others"] = "all"


ORACLE_OBJECTIVES = {"all": "true", "others": "true-others"}  # players -> Problem.objectives


class OracleObjectives(GTPSLAM):
    """ORACLE (reads the truth): GTP-SLAM on :meth:`EpisodeLog.oracle_problem` (the drivers' true
    objectives). Options: GTP-SLAM's and ``players`` (``"all"``, default: every driver's true
    objective; ``"others"``: the non-ego drivers', the ego told its nominal one). Diagnostics are
    GTP-SLAM's; ``extra["oracle"]`` is True and ``extra["oracle_players"]`` the option."""

    name = "oracle-objectives"
    Options = OracleObjectivesOptions
    reads_truth: ClassVar[bool] = True  # the benchmark gives it EpisodeLog.oracle_problem(players=oracle_players)

    @property
    def oracle_players(self) -> str:
        """The ``players`` of the :meth:`EpisodeLog.oracle_problem` it needs."""
        return self._options.players

    def estimate(self, problem: Problem) -> Estimate:
        check_problem(self.name, problem)
        wanted = ORACLE_OBJECTIVES[self._options.players]
        if problem.objectives != wanted:
            raise EstimatorError(
                f"estimator {self.name!r} is an oracle: it needs EpisodeLog.oracle_problem(players="
                f"{self._options.players!r}) (objectives {wanted!r}), got a problem with objectives "
                f"{problem.objectives!r}"
            )
        est = super().estimate(problem)
        extra = {**est.diagnostics.extra, "oracle": True, "oracle_players": self._options.players}
        return replace(est, diagnostics=replace(est.diagnostics, extra=extra))
