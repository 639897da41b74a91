"""The yaw-rate action: a highway-env :class:`~highway_env.envs.common.action.ActionType`."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.action import ActionType

from gtpslam_env.highway.errors import ActionError
from gtpslam_env.highway.vehicle import DubinsVehicle

if TYPE_CHECKING:
    from highway_env.envs.common.abstract import AbstractEnv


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


class YawRateAction(ActionType):
    """A continuous yaw-rate command ``ω`` [rad/s]: ``Box(-max_yaw_rate, max_yaw_rate, (1,), float32)``.

    Finite out-of-range values are clipped to the box; NaN, ±inf and wrong shapes raise
    :class:`~gtpslam_env.highway.errors.ActionError`.
    """

    def __init__(self, env: AbstractEnv, max_yaw_rate: float, **kwargs: Any) -> None:
        super().__init__(env)
        self.max_yaw_rate = float(max_yaw_rate)
        self._space = spaces.Box(-self.max_yaw_rate, self.max_yaw_rate, shape=(1,), dtype=np.float32)
        self.last_action = np.zeros(1, dtype=np.float32)

    def space(self) -> spaces.Box:
        """The action space (the same object on every call, so seeding it sticks)."""
        return self._space

    @property
    def vehicle_class(self) -> type[DubinsVehicle]:
        return DubinsVehicle

    def control(self, action: Any, who: str = "action") -> float:
        """The validated, clipped yaw rate of ``action`` (see :func:`yaw_rate`)."""
        return yaw_rate(action, self.max_yaw_rate, who)

    def act(self, action: Any) -> None:
        """Set the controlled vehicle's yaw rate (highway-env's ``ActionType.act`` protocol)."""
        value = self.control(action)
        self.controlled_vehicle.act(value)
        self.last_action = np.array([value], dtype=np.float32)
