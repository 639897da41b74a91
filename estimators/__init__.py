"""Estimator plugins: read an episode's :class:`~gtpslam_env.log.Problem`, return an :class:`Estimate`.

>>> import estimators
>>> estimators.names()[:4]
['gtp-slam', 'potential', 'bundle-adjustment', 'prediction']
"""

from estimators.base import Covariances, Diagnostics, Estimate, Estimator, EstimatorError, OptionsEstimator
from estimators.online import (
    ONLINE_ENTRY_POINT_GROUP,
    OnlineEstimate,
    OnlineEstimator,
    OnlineInputError,
    OnlineRun,
    OnlineStart,
    StepReturns,
    run_online,
)
from estimators.registry import (
    ENTRY_POINT_GROUP,
    factory,
    make,
    make_online,
    names,
    online_names,
    parse_spec,
    register,
    register_online,
)

__all__ = [
    "ENTRY_POINT_GROUP",
    "ONLINE_ENTRY_POINT_GROUP",
    "OnlineEstimate",
    "OnlineEstimator",
    "OnlineInputError",
    "OnlineRun",
    "OnlineStart",
    "StepReturns",
    "Covariances",
    "Diagnostics",
    "Estimate",
    "Estimator",
    "EstimatorError",
    "OptionsEstimator",
    "factory",
    "make",
    "make_online",
    "names",
    "online_names",
    "parse_spec",
    "register",
    "register_online",
    "run_online",
]
