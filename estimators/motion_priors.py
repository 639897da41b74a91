"""``motion-priors``: GTP-SLAM's factor graph without the game's interaction terms.

The ablation every claim about game priors is paired with. Each driver keeps its own
lane, heading, control-effort and dynamics terms and the observer's measurements; the
1/d interaction terms between drivers are removed (:meth:`gtpslam_env.game.Game.without_interactions`),
and the rest is solved exactly as ``gtp-slam`` solves it: the same start conditioning,
the same joint solve and IBR certificate, the same options. What is left couples the
drivers only through the measurements, so the difference between ``gtp-slam`` and
``motion-priors`` on the same problem is what the *game* adds over a motion model.
"""

from __future__ import annotations

from dataclasses import replace

from estimators.base import Estimate
from estimators.gtp_slam import GTPSLAM
from gtpslam_env.problem import Problem


class MotionPriors(GTPSLAM):
    """GTP-SLAM with the interaction terms removed (see the module docstring).

    Takes every ``gtp-slam`` option. Diagnostics are ``gtp-slam``'s, with
    ``extra["interactions"] = False``.
    """

    name = "motion-priors"

    def estimate(self, problem: Problem) -> Estimate:
        estimate = super().estimate(replace(problem, game=problem.game.without_interactions()))
        diagnostics = replace(estimate.diagnostics, extra={**estimate.diagnostics.extra, "interactions": False})
        return replace(estimate, diagnostics=diagnostics)
