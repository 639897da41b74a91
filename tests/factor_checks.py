"""Checks shared by the factor tests: a GTSAM factor's Jacobians, analytic and numerical."""

from __future__ import annotations

import gtsam
import numpy as np


def sub_values(values: gtsam.Values, keys) -> gtsam.Values:
    """The entries of ``keys`` alone (``x`` keys are Pose2, the rest vectors)."""
    sub = gtsam.Values()
    for key in keys:
        if gtsam.Symbol(key).chr() == ord("x"):
            sub.insert(key, values.atPose2(key))
        else:
            sub.insert(key, values.atVector(key))
    return sub


def numerical_jacobians(factor, values: gtsam.Values, h: float = 1e-6) -> list[np.ndarray]:
    """Central differences of the whitened error w.r.t. each key's tangent (via Values.retract)."""
    keys = list(factor.keys())
    sub = sub_values(values, keys)
    dims = {key: sub.zeroVectors().at(key).size for key in keys}
    out = []
    for key in keys:
        cols = []
        for d in range(dims[key]):
            errs = []
            for sign in (1.0, -1.0):
                delta = gtsam.VectorValues()
                for k2 in keys:
                    e = np.zeros(dims[k2])
                    if k2 == key:
                        e[d] = sign * h
                    delta.insert(k2, e)
                errs.append(factor.whitenedError(sub.retract(delta)))
            cols.append((errs[0] - errs[1]) / (2 * h))
        out.append(np.stack(cols, axis=1))
    return out


def analytic_jacobians(factor, values: gtsam.Values) -> list[np.ndarray]:
    """The whitened Jacobian blocks of ``factor`` linearised at ``values``, one per key."""
    a, _ = gtsam.JacobianFactor(factor.linearize(values)).jacobian()
    out, col = [], 0
    for key in factor.keys():
        d = values.zeroVectors().at(key).size
        out.append(a[:, col : col + d])
        col += d
    return out
