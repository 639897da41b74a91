"""Estimator plugins: read an episode's :class:`~gtpslam_env.log.Problem`, return an :class:`Estimate`.

>>> import estimators
>>> estimators.names()[:4]
['gtp-slam', 'potential', 'bundle-adjustment', 'prediction']
"""

from estimators.base import Diagnostics, Estimate, Estimator, EstimatorError, OptionsEstimator
from estimators.registry import ENTRY_POINT_GROUP, factory, make, names, parse_spec, register

__all__ = [
    "ENTRY_POINT_GROUP",
    "Diagnostics",
    "Estimate",
    "Estimator",
    "EstimatorError",
    "OptionsEstimator",
    "factory",
    "make",
    "names",
    "parse_spec",
    "register",
]
