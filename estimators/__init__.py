"""Estimator plugins: read an episode's :class:`~gtpslam_env.problem.Problem`, return an :class:`Estimate`.

One registry holds every estimator, each of a kind (batch or online), and one function runs
any of them on a log (:func:`run`: batch, online or oracle):

>>> import estimators
>>> estimators.names()[:4]
['gtp-slam', 'potential', 'bundle-adjustment', 'prediction']
>>> estimators.names(kind="online")[:2]
['gtp-slam-online', 'bundle-adjustment-online']
"""

from estimators.base import Covariances, Diagnostics, Estimate, Estimator, EstimatorError, OptionsEstimator
from estimators.online import (
    OnlineEstimate,
    OnlineEstimator,
    OnlineInputError,
    OnlineRun,
    OnlineStart,
    StepReturns,
)
from estimators.registry import (
    DEPRECATED_ONLINE_GROUP,
    ENTRY_POINT_GROUP,
    KINDS,
    factory,
    kind_of,
    kind_of_object,
    make,
    names,
    parse_spec,
    register,
)
from estimators.runner import Run, run

__all__ = [
    "DEPRECATED_ONLINE_GROUP",
    "ENTRY_POINT_GROUP",
    "KINDS",
    "Covariances",
    "Diagnostics",
    "Estimate",
    "Estimator",
    "EstimatorError",
    "OnlineEstimate",
    "OnlineEstimator",
    "OnlineInputError",
    "OnlineRun",
    "OnlineStart",
    "OptionsEstimator",
    "Run",
    "StepReturns",
    "factory",
    "kind_of",
    "kind_of_object",
    "make",
    "names",
    "parse_spec",
    "register",
    "run",
]
