"""The yaw-rate action: its space and the validation of an action (no highway-env needed)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from gymnasium import spaces

from gtpslam_env.errors import ActionError


def yaw_rate(action: Any, max_yaw_rate: float, who: str = "action") -> float:
    """The yaw rate [rad/s] an action asks for, clipped to ``[-max_yaw_rate, max_yaw_rate]``.

    ``action`` is a number or an array of shape ``(1,)`` (or ``()``). Anything else — a
    wrong shape, a non-numeric value, NaN or ±inf — raises :class:`ActionError` naming
    ``who``, the value and what was expected. Finite values outside the bound are clipped,
    the Gymnasium/PettingZoo convention for ``Box`` actions.
    """
    arr = np.asarray(action)
    if arr.dtype.kind not in "fiu":
        raise ActionError(
            f"{who} = {action!r} is not numeric: expected a yaw rate [rad/s], an array of shape (1,) "
            f"in [{-max_yaw_rate}, {max_yaw_rate}]"
        )
    if arr.shape != (1,) and arr.shape != ():
        raise ActionError(
            f"{who} has shape {arr.shape} ({action!r}): expected shape (1,), one yaw rate [rad/s] "
            f"in [{-max_yaw_rate}, {max_yaw_rate}]"
        )
    value = float(arr.item())
    if not math.isfinite(value):
        raise ActionError(
            f"{who} = {value!r} is not finite: expected a yaw rate [rad/s] in [{-max_yaw_rate}, {max_yaw_rate}]"
        )
    return min(max(value, -max_yaw_rate), max_yaw_rate)


def action_space(max_yaw_rate: float) -> spaces.Box:
    """The yaw-rate action space ``Box(-max_yaw_rate, max_yaw_rate, (1,), float32)`` [rad/s]."""
    return spaces.Box(-float(max_yaw_rate), float(max_yaw_rate), shape=(1,), dtype=np.float32)
