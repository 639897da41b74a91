"""The opponent registry: driver policies found by name, imported lazily.

``config["opponent"]`` names the policy that drives the non-ego vehicles of the
Gymnasium env (and every vehicle in ``gtpslam episode``); ``config["opponent_options"]``
are passed to its constructor. Known names:

============== ==================================== ===========================================
name           class                                what it does
============== ==================================== ===========================================
lane-keeping   ``agents.scripted.LaneKeepingAgent`` feedback on lateral error and heading
random         ``agents.scripted.RandomAgent``      seeded uniform yaw rate
nash           ``agents.nash.NashAgent``            its part of the open-loop Nash equilibrium
feedback  ``agents.feedback.NashFeedback…``    feedback Nash strategy on the true states
receding  ``agents.nash.RecedingHorizonNash…`` re-solves every ``replan_every`` steps
``None``       (built in)                           zero yaw rate (drives straight)
============== ==================================== ===========================================

The protocol. A policy is built once per episode, per vehicle, by
``cls.from_scenario(scenario, agent_index, **options)`` if the class defines that
classmethod (a Nash driver uses it to share one equilibrium solve between the vehicles
of an episode), else by ``cls(scenario, agent_index, **options)``. It is then called as
``policy(observation, step) -> action`` once per step while its vehicle drives, with that
vehicle's observation dict (see :mod:`gtpslam_env.observation`) and the index
``k`` of the state it shows (0 at reset); the action is a yaw rate, shape ``(1,)``.
``gtpslam_env`` imports no policy module until one is asked for by name.

World state. A policy object with the attribute ``uses_world_state = True`` is called
(:func:`act`, by the Gymnasium env and ``gtpslam episode``) as
``policy(observation, step, world_states)`` instead, where
``world_states`` is the ``(N, 3)`` array of every vehicle's true state ``(px, py, θ)`` at
step ``k`` (the states the observation shows; vehicles that finished keep coasting, see
:mod:`gtpslam_env.simulation`): a feedback or game-theoretic driver reacts to what the
others, the ego included, actually did (``"feedback"`` is one). The array belongs to
the simulator: read it, do not modify it. Opponents always receive the observation dict, also under
``config["observation"] = "flat"``.

Batched form. The built-in names (and ``None``) also have a batched implementation
(:data:`BATCHED_OPPONENTS`, built by :func:`batch_opponent`) that drives every non-ego vehicle of
``B`` worlds in one array call and reproduces the per-vehicle policies' actions exactly (float32
included): ``cls(config, num_worlds, **options)``, then ``start(world, scenario)`` at each world's
reset (or, where the class has it, ``start_worlds(worlds, batch)`` once per reset with the reset's
:class:`~gtpslam_env.scenario.ScenarioBatch`: the same as ``start(worlds[i], batch[i])`` of each, and the batch
builds a world's full scenario only when asked for; ``"feedback"`` has one) and
``actions(steps (B,), states (B, N, 3), stepped (B, N)) -> (B, N) float32`` once per step
(column 0, the ego, is ignored). The vector env (:mod:`gtpslam_env.envs.vector`) uses them, and
the Gymnasium env steps its built-in opponents through them with ``B = 1``: through
``world_actions(step, states (N, 3), stepped (N,)) -> (N,) float32`` where the class has it (the
same numbers as ``actions`` of one world, with fewer array calls; ``"feedback"`` has one). ``"receding"``
(a game solve per vehicle every few steps) has none.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np

from gtpslam_env.config import ConfigError
from gtpslam_env.scenario import Scenario

OPPONENTS: dict[str, tuple[str, str]] = {
    "lane-keeping": ("agents.scripted", "LaneKeepingAgent"),
    "random": ("agents.scripted", "RandomAgent"),
    "open-loop": ("agents.nash", "NashAgent"),
    "feedback": ("agents.feedback", "NashFeedbackAgent"),
    "receding": ("agents.nash", "RecedingHorizonNashAgent"),
}


class Policy(Protocol):
    """A driver: observation dict (and the step index) in, yaw-rate action ``(1,)`` out."""

    def __call__(self, observation: Mapping[str, np.ndarray], step: int | None = None) -> np.ndarray: ...


class StraightPolicy:
    """Zero yaw rate at every step (``config["opponent"] = None``)."""

    def __init__(self, scenario: Scenario | None = None, agent_index: int = 0) -> None:
        self.agent_index = agent_index

    def __call__(self, observation: Mapping[str, np.ndarray] | None = None, step: int | None = None) -> np.ndarray:
        return np.zeros(1, dtype=np.float32)

    act = __call__


class StraightBatch:
    """The batched form of :class:`StraightPolicy` (``None``): zero yaw rates."""

    def __init__(self, config: Mapping[str, Any], num_worlds: int) -> None:
        self.num_vehicles = len(config["start_lanes"])

    def start(self, world: int, scenario: Scenario) -> None:
        """Nothing to set up."""

    def actions(self, steps: np.ndarray, states: np.ndarray, stepped: np.ndarray) -> np.ndarray:
        """Zeros ``(B, N)`` float32."""
        return np.zeros(stepped.shape, dtype=np.float32)


# the batched forms of the built-in opponents, keyed by name (see the module docstring)
BATCHED_OPPONENTS: dict[str | None, tuple[str, str]] = {
    None: ("gtpslam_env.opponents", "StraightBatch"),
    "lane-keeping": ("agents.scripted", "LaneKeepingBatch"),
    "random": ("agents.scripted", "RandomBatch"),
    "open-loop": ("agents.nash", "NashBatch"),
    "feedback": ("agents.feedback", "NashFeedbackBatch"),
}
_BUILTIN = dict(OPPONENTS)


def has_batch_opponent(name: str | None) -> bool:
    """Whether ``name`` is a built-in opponent with a batched form (and has not been re-registered)."""
    if name is None:
        return True
    return name in BATCHED_OPPONENTS and OPPONENTS.get(name) == _BUILTIN.get(name)


def batch_opponent(name: str | None, config: Mapping[str, Any], num_worlds: int, **options: Any) -> Any:
    """The batched form of opponent ``name`` for ``num_worlds`` worlds of ``config``.

    Raises :class:`~gtpslam_env.config.ConfigError` for an unknown name, a name without a batched
    form (listing those that have one) and options the policy does not accept.
    """
    opponent_class(name)  # an unknown or unavailable name: its own clear error
    if not has_batch_opponent(name):
        known = ", ".join(repr(n) for n in BATCHED_OPPONENTS)
        raise ConfigError(
            f"config['opponent'] = {name!r} has no batched form, so the vector env cannot drive it: expected one of "
            f"{known}; use the single env (gym.make) for {name!r}"
        )
    module_name, attr = BATCHED_OPPONENTS[name]
    cls = getattr(importlib.import_module(module_name), attr)
    try:
        inspect.signature(cls).bind(config, num_worlds, **options)
    except TypeError as exc:
        raise ConfigError(f"config['opponent_options'] = {options!r} is invalid for opponent {name!r}: {exc}") from exc
    try:
        return cls(config, num_worlds, **options)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"config['opponent_options'] = {options!r} is invalid for opponent {name!r}: {exc}") from exc


def names() -> list[str]:
    """The registered opponent names."""
    return sorted(OPPONENTS)


def opponent_class(name: str | None) -> type:
    """The policy class registered as ``name``, imported now.

    Raises :class:`~gtpslam_env.config.ConfigError` for an unknown name (listing the known
    ones) or a registered one whose module or class is not available.
    """
    if name is None:
        return StraightPolicy
    if name not in OPPONENTS:
        raise ConfigError(
            f"config['opponent'] = {name!r} is not a known opponent: expected None or one of "
            + ", ".join(repr(n) for n in names())
        )
    module_name, attr = OPPONENTS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is None or not module_name.startswith(exc.name):
            raise  # the policy module exists but one of its own imports is missing
        raise ConfigError(
            f"config['opponent'] = {name!r} needs {module_name}.{attr}, but module {module_name!r} "
            f"is not available ({exc}); known opponents: {', '.join(names())}"
        ) from exc
    return getattr(module, attr)


def act(policy: Policy, observation: Mapping[str, np.ndarray], step: int, world_states: np.ndarray) -> np.ndarray:
    """``policy``'s action at ``step``: ``policy(observation, step, world_states)`` for a policy
    with ``uses_world_state = True``, else ``policy(observation, step)`` (see the module docstring)."""
    if getattr(policy, "uses_world_state", False):
        return policy(observation, step, world_states)
    return policy(observation, step)


def make_opponent(name: str | None, scenario: Scenario, agent_index: int, **options: Any) -> Policy:
    """Construct the policy ``name`` driving vehicle ``agent_index`` of ``scenario``.

    ``options`` go to the constructor; options it does not accept raise
    :class:`~gtpslam_env.config.ConfigError` naming them.
    """
    cls = opponent_class(name)
    build = getattr(cls, "from_scenario", cls)
    try:
        inspect.signature(build).bind(scenario, agent_index, **options)
    except TypeError as exc:
        raise ConfigError(f"config['opponent_options'] = {options!r} is invalid for opponent {name!r}: {exc}") from exc
    return build(scenario, agent_index, **options)
