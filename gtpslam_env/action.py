"""The action: its space and the validation of an action (no highway-env needed).

A vehicle's action is its yaw rate ``(1,)`` [rad/s] (:func:`yaw_rate`), or with the speed channel
(``config["longitudinal"] = "acceleration"``) the pair ``(yaw rate [rad/s], acceleration [m/s²])``
``(2,)`` (:func:`speed_channel_action`); :func:`action_space` is the matching ``Box``."""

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


def speed_channel_action(
    action: Any, max_yaw_rate: float, max_acceleration: float, who: str = "action"
) -> tuple[float, float]:
    """The yaw rate [rad/s] and acceleration [m/s²] an action of the speed channel asks for, each clipped to
    its bound (``±max_yaw_rate``, ``±max_acceleration``).

    ``action`` is an array of shape ``(2,)``: ``(yaw rate, acceleration)``. A wrong shape, a non-numeric
    value, NaN or ±inf raises :class:`ActionError` naming ``who``, the entry, the value and what was expected.
    """
    expected = (
        f"an array of shape (2,): (yaw rate [rad/s] in [{-max_yaw_rate}, {max_yaw_rate}], "
        f"acceleration [m/s²] in [{-max_acceleration}, {max_acceleration}])"
    )
    arr = np.asarray(action)
    if arr.dtype.kind not in "fiu":
        raise ActionError(f"{who} = {action!r} is not numeric: expected {expected}")
    if arr.shape != (2,):
        raise ActionError(f"{who} has shape {arr.shape} ({action!r}): expected {expected} (the speed channel)")
    yaw, accel = (float(v) for v in arr)
    for name, value in (("yaw rate", yaw), ("acceleration", accel)):
        if not math.isfinite(value):
            raise ActionError(f"{who}: its {name} {value!r} is not finite: expected {expected}")
    return min(max(yaw, -max_yaw_rate), max_yaw_rate), min(max(accel, -max_acceleration), max_acceleration)


def action_space(max_yaw_rate: float, max_acceleration: float | None = None) -> spaces.Box:
    """The yaw-rate action space ``Box(-max_yaw_rate, max_yaw_rate, (1,), float32)`` [rad/s]; with
    ``max_acceleration`` (the speed channel) the ``(2,)`` box of (yaw rate [rad/s], acceleration [m/s²])."""
    if max_acceleration is None:
        return spaces.Box(-float(max_yaw_rate), float(max_yaw_rate), shape=(1,), dtype=np.float32)
    high = np.array([max_yaw_rate, max_acceleration], dtype=np.float32)
    return spaces.Box(-high, high, dtype=np.float32)


def env_action_space(config: Any) -> spaces.Box:
    """:func:`action_space` of a validated config (the ``(2,)`` box when ``longitudinal = "acceleration"``)."""
    speed_channel = config.get("longitudinal", "constant") == "acceleration"
    return action_space(config["max_yaw_rate"], config["max_acceleration"] if speed_channel else None)
