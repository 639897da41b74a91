"""Simple scripted drivers: lane keeping by feedback, uniform random yaw rates, and two
aggressive egos that test whether the other drivers get out of the way.

- :class:`LaneKeepingAgent`, :class:`RandomAgent` (and their batched forms);
- :class:`CutInAgent`: steers into the occupied lane next to it, beside the nearest vehicle there;
- :class:`TailgateAgent`: moves into the lane of the nearest slower vehicle ahead and stays there,
  closing the gap (its speed is constant: it cannot brake).

All follow the opponent protocol of :mod:`gtpslam_env.opponents`: constructed once per
episode as ``cls(scenario, agent_index, **options)`` and called
``policy(observation, step)`` (or ``policy.act(...)``; ``step`` may be left out) once per
step, returning a yaw-rate action of shape ``(1,)`` (``float32``, within
``[-max_yaw_rate, max_yaw_rate]``). The observation may be the dict or the flat vector of
``config["observation"] = "flat"`` (see :mod:`gtpslam_env.observation`), normalised or not as
the scenario's config has it (``config["normalize_observation"]``): the drivers read it in metres
and radians (:func:`gtpslam_env.observation.physical`). The aggressive egos
also take the true ``world_states`` ``(N, 3)`` as a third argument (``uses_world_state``); without
it they read the other vehicles' positions from the observation's inter-vehicle returns.

With the speed channel (``longitudinal="acceleration"``) the lane keeper and the aggressive egos keep their
constant speed: they return ``(yaw rate, 0)`` ``(2,)`` (the env's action), and the aggressive egos take the
world states ``(N, 4)`` (pose and speed).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from gtpslam_env import sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.observation import active_normalization, flat_layout, physical
from gtpslam_env.scenario import Scenario


def lane_keeping_yaw_rate(
    y: np.ndarray, theta: np.ndarray, target: np.ndarray, gain_lateral: float, gain_heading: float, max_yaw_rate: float
) -> np.ndarray:
    """The lane-keeping law, elementwise:
    ``ω = clip(−gain_lateral·(p_y − y_target) − gain_heading·wrap(θ), ±max_yaw_rate)``."""
    omega = -gain_lateral * (y - target) - gain_heading * wrap_angle(theta)
    return np.clip(omega, -max_yaw_rate, max_yaw_rate)


def road_lane_keeping_yaw_rate(
    road, states: np.ndarray, target: np.ndarray, speed: np.ndarray, dt: float, gains: tuple[float, float, float]
) -> np.ndarray:
    """The lane-keeping law on a curved road (:func:`gtpslam_env.road.lane_error`): the lane's yaw rate
    plus :func:`lane_keeping_yaw_rate` on the lateral offset and the heading error, clipped; ``gains``
    ``(gain_lateral, gain_heading, max_yaw_rate)``."""
    from gtpslam_env.road import lane_error

    d, heading_error, u_ff = lane_error(road, states, speed, dt)
    gain_lateral, gain_heading, max_yaw_rate = gains
    return np.clip(u_ff - gain_lateral * (d - target) - gain_heading * heading_error, -max_yaw_rate, max_yaw_rate)


def random_agent_generator(seed: int | None, agent_index: int) -> np.random.Generator:
    """The generator of :class:`RandomAgent` ``agent_index`` with ``seed`` (``None``: unseeded)."""
    entropy = None if seed is None else [int(seed), int(agent_index)]
    return np.random.default_rng(np.random.SeedSequence(entropy))


class LaneKeepingAgent:
    """Steer to the vehicle's lane target with a PD law on lateral error and heading.

    ``ω = clip(−gain_lateral·(p_y − y_target) − gain_heading·θ, ±max_yaw_rate)``, where
    ``y_target`` is the driver's own lane target now (a lateral offset), read from the observation's
    ``"lane_target"`` (its first entry) and ``(p_y, θ)`` from its ``"state"`` (the vehicle's
    own true state). A flat observation (``config["observation"] = "flat"``) is unflattened
    with the scenario's config, and a normalised one (``config["normalize_observation"]``, the
    default) is read back in metres and radians with the scenario's constants. Given an
    observation without ``"lane_target"``, the target
    is the scenario's lane plan (with the driver's hidden lane offset:
    ``scenario.true_game.lane_targets``) at step ``k``: the ``step`` passed in or, when it is
    left out, the number of calls since construction (one per step: make one agent per
    episode, or call :meth:`reset`). The default gains are
    about critically damped at 30 m/s and 5 Hz: a 4 m lane change comes within 0.4 m of
    the new lane in about 3 s, without overshoot. On a curved road (the ``ring``) the law adds the
    lane's yaw rate and reads the lateral offset and the heading error off the road description
    (:func:`road_lane_keeping_yaw_rate`).

    Args:
        scenario: the episode's :class:`~gtpslam_env.scenario.Scenario`.
        agent_index: the vehicle this agent drives.
        gain_lateral: [rad/s per m] of lateral error.
        gain_heading: [1/s]: rad/s per rad of heading.
        max_yaw_rate: the bound [rad/s]; default the scenario's ``max_yaw_rate``.
    """

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int,
        *,
        gain_lateral: float = 0.06,
        gain_heading: float = 2.7,
        max_yaw_rate: float | None = None,
    ) -> None:
        self.agent_index = int(agent_index)
        self.lane_targets = np.asarray(scenario.true_game.lane_targets[self.agent_index], dtype=float)
        self.gain_lateral = float(gain_lateral)
        self.gain_heading = float(gain_heading)
        self.max_yaw_rate = float(scenario.config["max_yaw_rate"] if max_yaw_rate is None else max_yaw_rate)
        self.step = 0
        self._road = None if scenario.road.kind == "straight" else scenario.road
        self._speed = float(scenario.true_game.speed[self.agent_index])
        self._speed_channel = scenario.true_game.speed_channel  # then (yaw rate, acceleration 0): it keeps its speed
        self._dt = float(scenario.config["dt"])
        layout = flat_layout(scenario.config)
        self._flat_size = next(reversed(layout.values()))[0].stop
        self._state_slice, self._target_index = layout["state"][0], layout["lane_target"][0].start
        norm = active_normalization(scenario.config)
        # (offset, scale) of the state and of the lane target: the observation's normalisation undone
        self._units = None
        if norm is not None:
            state_off, state_scale = norm.offset["state"], norm.scale["state"]
            target_off, target_scale = norm.offset["lane_target"][0], norm.scale["lane_target"][0]
            self._units = (state_off, state_scale, target_off, target_scale)

    def reset(self) -> None:
        """Start again at step 0."""
        self.step = 0

    def act(self, observation: Mapping[str, np.ndarray], step: int | None = None) -> np.ndarray:
        """The yaw rate ``(1,)`` for an observation (dict or flat) of state ``step`` (default: the call count)."""
        if step is not None:
            self.step = int(step)
        units = self._units
        if isinstance(observation, np.ndarray) and observation.shape == (self._flat_size,):
            state = observation[self._state_slice].astype(float)
            target = float(observation[self._target_index])
            if units is not None:
                target = target * units[3] + units[2]
        else:
            state = np.asarray(observation["state"], dtype=float)
            if "lane_target" in observation:
                target = float(observation["lane_target"][0])
                if units is not None:
                    target = target * units[3] + units[2]
            else:
                target = self.lane_targets[min(self.step, self.lane_targets.shape[0] - 1)]
        if units is not None:
            state = state * units[1] + units[0]
        self.step += 1
        if self._road is not None:
            gains = (self.gain_lateral, self.gain_heading, self.max_yaw_rate)
            omega = road_lane_keeping_yaw_rate(self._road, state, target, self._speed, self._dt, gains)
        else:
            _, y, theta = state
            omega = lane_keeping_yaw_rate(y, theta, target, self.gain_lateral, self.gain_heading, self.max_yaw_rate)
        return np.array([omega, 0.0] if self._speed_channel else [omega], dtype=np.float32)

    __call__ = act


class RandomAgent:
    """A uniform random yaw rate in ``[-max_yaw_rate, max_yaw_rate]`` at every step.

    Seeded: ``seed`` (default: the scenario's seed) is combined with ``agent_index``, so
    each vehicle draws its own sequence and the same seed repeats it. With neither a seed
    nor a seeded scenario the draws are unseeded.
    """

    def __init__(
        self,
        scenario: Scenario | None = None,
        agent_index: int = 0,
        *,
        seed: int | None = None,
        max_yaw_rate: float | None = None,
    ) -> None:
        self.agent_index = int(agent_index)
        if max_yaw_rate is None:
            max_yaw_rate = scenario.config["max_yaw_rate"] if scenario is not None else 0.5
        self.max_yaw_rate = float(max_yaw_rate)
        if seed is None and scenario is not None:
            seed = scenario.seed
        self.rng = random_agent_generator(seed, self.agent_index)

    def act(self, observation: Mapping[str, np.ndarray] | None = None, step: int | None = None) -> np.ndarray:
        """A fresh uniform yaw rate ``(1,)`` (the observation is ignored)."""
        return self.rng.uniform(-self.max_yaw_rate, self.max_yaw_rate, size=1).astype(np.float32)

    __call__ = act


class LaneKeepingBatch:
    """The ``"lane-keeping"`` opponents of ``B`` worlds at once (the vector env's): the law of
    :class:`LaneKeepingAgent` (:func:`lane_keeping_yaw_rate`) on every vehicle's true state and its
    lane target at the step, float32 actions. Options as :class:`LaneKeepingAgent`'s."""

    def __init__(
        self,
        config: Mapping,
        num_worlds: int,
        *,
        gain_lateral: float = 0.06,
        gain_heading: float = 2.7,
        max_yaw_rate: float | None = None,
    ) -> None:
        from gtpslam_env.config import horizon

        self.gain_lateral = float(gain_lateral)
        self.gain_heading = float(gain_heading)
        self.max_yaw_rate = float(config["max_yaw_rate"] if max_yaw_rate is None else max_yaw_rate)
        self.horizon = horizon(config)
        self.lane_targets = np.zeros((int(num_worlds), self.horizon + 1, len(config["start_lanes"])))  # step-major
        from gtpslam_env.config import vehicle_speeds
        from gtpslam_env.scenario import make_road

        road = make_road(config)
        self._road = None if road.kind == "straight" else road
        self._speeds = vehicle_speeds(config)
        self._dt = float(config["dt"])

    def start(self, world: int, scenario: Scenario) -> None:
        """World ``world`` starts an episode of ``scenario``."""
        self.lane_targets[world] = scenario.true_game.lane_targets.T

    def actions(self, steps: np.ndarray, states: np.ndarray, stepped: np.ndarray) -> np.ndarray:
        """Every vehicle's action ``(B, N)`` float32 at steps ``(B,)`` and true states ``(B, N, 3)``."""
        target = self.lane_targets[np.arange(steps.size), np.minimum(steps, self.horizon)]
        if self._road is not None:
            gains = (self.gain_lateral, self.gain_heading, self.max_yaw_rate)
            omega = road_lane_keeping_yaw_rate(self._road, states, target, self._speeds, self._dt, gains)
            return omega.astype(np.float32)
        omega = lane_keeping_yaw_rate(
            states[..., 1], states[..., 2], target, self.gain_lateral, self.gain_heading, self.max_yaw_rate
        )
        return omega.astype(np.float32)


class RandomBatch:
    """The ``"random"`` opponents of ``B`` worlds at once: each vehicle draws from the generator
    :class:`RandomAgent` would (:func:`random_agent_generator`), one value per step it drives, in
    chunks of ``chunk`` draws per call (the same numbers). Options as :class:`RandomAgent`'s."""

    def __init__(
        self, config: Mapping, num_worlds: int, *, seed: int | None = None, max_yaw_rate: float | None = None
    ) -> None:
        self.seed = seed
        self.max_yaw_rate = float(config["max_yaw_rate"] if max_yaw_rate is None else max_yaw_rate)
        self.chunk = 32
        n = len(config["start_lanes"])
        b = int(num_worlds)
        self._rngs: list[list[np.random.Generator | None]] = [[None] * n for _ in range(b)]
        self._values = np.zeros((b, n, self.chunk))
        self._cursor = np.full((b, n), self.chunk, dtype=np.int64)

    def start(self, world: int, scenario: Scenario) -> None:
        """World ``world`` starts an episode of ``scenario``: fresh generators for its vehicles 1..N-1."""
        seed = scenario.seed if self.seed is None else self.seed
        row = self._rngs[world]
        for i in range(1, len(row)):
            row[i] = random_agent_generator(seed, i)
        self._cursor[world] = self.chunk

    def actions(self, steps: np.ndarray, states: np.ndarray, stepped: np.ndarray) -> np.ndarray:
        """Every driving non-ego vehicle's next draw ``(B, N)`` float32 (others: 0)."""
        need = stepped.copy()
        need[:, 0] = False
        m = self.max_yaw_rate
        for w, i in zip(*np.nonzero(need & (self._cursor >= self.chunk)), strict=True):
            self._values[w, i] = self._rngs[w][i].uniform(-m, m, size=self.chunk)
            self._cursor[w, i] = 0
        b, n = need.shape
        values = self._values[np.arange(b)[:, None], np.arange(n)[None, :], np.minimum(self._cursor, self.chunk - 1)]
        self._cursor += need
        return np.where(need, values, 0.0).astype(np.float32)


class _AggressiveEgo:
    """The shared part of :class:`CutInAgent` and :class:`TailgateAgent`: pick a target lane once
    (:meth:`_choose`, called every step until it returns a lane), then hold it with the
    lane-keeping law (:func:`lane_keeping_yaw_rate`); before that, keep the vehicle's own lane plan."""

    uses_world_state = True

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int = 0,
        *,
        gain_lateral: float,
        gain_heading: float,
        max_yaw_rate: float | None,
        reach: float,
    ) -> None:
        n = int(scenario.n_vehicles)
        if isinstance(agent_index, bool) or not isinstance(agent_index, (int, np.integer)) or not 0 <= agent_index < n:
            raise ValueError(f"agent_index {agent_index!r} is not a vehicle of the scenario (0..{n - 1})")
        for name, value in (("gain_lateral", gain_lateral), ("gain_heading", gain_heading), ("reach", reach)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value) or value <= 0:
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if scenario.road.kind != "straight":
            raise ValueError(
                f"{type(self).__name__} drives straight roads only (lanes at fixed y), "
                f"not the {scenario.road.kind!r} road of scenario {scenario.config['scenario']!r}"
            )
        self.agent_index = int(agent_index)
        self.config = scenario.config
        self.lane_centers = np.asarray(scenario.lane_centers, dtype=float)
        self.lane_targets = np.asarray(scenario.true_game.lane_targets[self.agent_index], dtype=float)
        self.speeds = np.asarray(scenario.true_game.speed, dtype=float)
        # the speed channel: world states (N, 4) with the speeds, actions (yaw rate, 0): it keeps its constant speed
        self._speed_channel = scenario.true_game.speed_channel
        self.gain_lateral = float(gain_lateral)
        self.gain_heading = float(gain_heading)
        self.max_yaw_rate = float(scenario.config["max_yaw_rate"] if max_yaw_rate is None else max_yaw_rate)
        self.reach = float(reach)
        self._others = np.array([j for j in range(n) if j != self.agent_index], dtype=np.int64)
        self.reset()

    def reset(self) -> None:
        """Start again at step 0, with no target chosen."""
        self.step = 0
        self.target_lane: int | None = None  # the lane held once chosen
        self.target_vehicle: int | None = None  # the vehicle that made it the choice

    def _lane(self, y: np.ndarray | float) -> np.ndarray:
        return np.argmin(np.abs(np.asarray(y, dtype=float)[..., None] - self.lane_centers), axis=-1)

    def _seen(self, observation, world_states) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Own state ``(3,)``, the other vehicles' indices and positions ``(M, 2)`` (those driving/sensed)."""
        if world_states is not None:
            states = np.asarray(world_states, dtype=float)
            shape = (self.speeds.size, 4 if self._speed_channel else 3)
            if states.shape != shape or not np.all(np.isfinite(states)):
                raise ValueError(f"world_states must be finite with shape {shape}, got {states.shape}")
            states = states[:, :3]
            own = states[self.agent_index]
            seen = np.ones(self._others.size, dtype=bool)
            if observation is not None and not isinstance(observation, np.ndarray) and "vehicles_mask" in observation:
                limited = self.config.get("vehicle_sensing_range") is not None or (
                    self.config.get("vehicle_field_of_view") is not None
                )
                if not limited:  # the mask is then exactly "still driving"
                    seen = np.asarray(observation["vehicles_mask"], dtype=bool)
            return own, self._others[seen], states[self._others[seen], :2]
        if observation is None:
            raise ValueError("neither world_states nor an observation was given")
        observation = physical(observation, self.config)  # dict or flat, normalised or not: metres
        own = np.asarray(observation["state"], dtype=float)
        seen = np.asarray(observation["vehicles_mask"], dtype=bool)
        positions = sensors.position_from_relative(own, np.asarray(observation["vehicles"], dtype=float)[seen])
        return own, self._others[seen], positions

    def _choose(self, own: np.ndarray, who: np.ndarray, positions: np.ndarray) -> tuple[int, int] | None:
        raise NotImplementedError

    def act(self, observation=None, step: int | None = None, world_states: np.ndarray | None = None) -> np.ndarray:
        """The yaw rate ``(1,)`` at state ``step`` (default: the call count)."""
        if step is not None:
            self.step = int(step)
        own, who, positions = self._seen(observation, world_states)
        if self.target_lane is None and who.size:
            choice = self._choose(own, who, positions)
            if choice is not None:
                self.target_vehicle, self.target_lane = choice
        if self.target_lane is None:
            target = self.lane_targets[min(self.step, self.lane_targets.shape[0] - 1)]
        else:
            target = self.lane_centers[self.target_lane]
        self.step += 1
        omega = lane_keeping_yaw_rate(own[1], own[2], target, self.gain_lateral, self.gain_heading, self.max_yaw_rate)
        return np.array([omega, 0.0] if self._speed_channel else [omega], dtype=np.float32)

    __call__ = act


class CutInAgent(_AggressiveEgo):
    """An ego that cuts in: it steers into an adjacent lane right beside a vehicle driving there.

    Every step until it has chosen, it looks for a vehicle in a lane next to its own that will be
    beside it when it arrives: along the road within ``reach`` [m] of it ``lead`` [s] from now, at
    the two vehicles' speeds (the scenario's). It then steers to the centre of that lane and holds
    it for the rest of the episode, whatever that vehicle does, so if the vehicle does not get out
    of the way they collide. The steering is the lane-keeping law with a stiffer lateral gain than
    :class:`LaneKeepingAgent`'s (default 0.12 rad/s per m: damping ≈ 0.7 at 30 m/s, most of the 4 m
    move in about 1.5 s). Before it has chosen it follows its own lane plan; where no vehicle ever
    comes beside it (the paper's ``highway``: one speed, 10 m stagger) it never cuts in.
    ``target_vehicle``/``target_lane``: the choice (``None`` before it is made).

    Args:
        scenario: the episode's :class:`~gtpslam_env.scenario.Scenario`.
        agent_index: the vehicle it drives (the ego of the Gymnasium env: 0).
        gain_lateral, gain_heading: the lane-keeping law's gains.
        max_yaw_rate: the bound [rad/s]; default the scenario's.
        reach: [m] how far along the road the vehicle may be from it on arrival (default 4 m:
            less than a car length, so a car that holds its lane is hit).
        lead: [s] the time it takes to arrive.
    """

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int = 0,
        *,
        gain_lateral: float = 0.12,
        gain_heading: float = 2.7,
        max_yaw_rate: float | None = None,
        reach: float = 4.0,
        lead: float = 1.5,
    ) -> None:
        if isinstance(lead, bool) or not isinstance(lead, (int, float)) or not 0.0 <= lead < float("inf"):
            raise ValueError(f"lead must be a finite number >= 0 [s], got {lead!r}")
        self.lead = float(lead)
        super().__init__(
            scenario,
            agent_index,
            gain_lateral=gain_lateral,
            gain_heading=gain_heading,
            max_yaw_rate=max_yaw_rate,
            reach=reach,
        )

    def _choose(self, own, who, positions):
        lane = int(self._lane(own[1]))
        lanes = self._lane(positions[:, 1])
        ahead = positions[:, 0] - own[0] + (self.speeds[who] - self.speeds[self.agent_index]) * self.lead
        beside = (np.abs(lanes - lane) == 1) & (np.abs(ahead) <= self.reach)
        if not beside.any():
            return None
        m = int(np.flatnonzero(beside)[np.argmin(np.abs(ahead[beside]))])
        return int(who[m]), int(lanes[m])


class TailgateAgent(_AggressiveEgo):
    """An ego that sits in the lane of a slower vehicle ahead and closes the gap.

    Every step until it has chosen, it looks for the nearest vehicle ahead of it (along the road,
    within ``reach`` [m]) that is slower than itself (the scenario's speeds); it then steers to
    that vehicle's lane centre and holds it for the rest of the episode. Its speed is constant
    (the world's Dubins cars cannot brake), so it closes the gap at the speed difference: if the
    slower vehicle does not change lanes, they collide. With no slower vehicle ahead (the paper's
    ``highway``: every car at 30 m/s) it follows its own lane plan. Steering and attributes as
    :class:`CutInAgent`'s (its lateral gain, 0.12, by default too).

    Args:
        scenario, agent_index, gain_lateral, gain_heading, max_yaw_rate: as :class:`CutInAgent`'s.
        reach: [m] how far ahead it looks.
    """

    def __init__(
        self,
        scenario: Scenario,
        agent_index: int = 0,
        *,
        gain_lateral: float = 0.12,
        gain_heading: float = 2.7,
        max_yaw_rate: float | None = None,
        reach: float = 60.0,
    ) -> None:
        super().__init__(
            scenario,
            agent_index,
            gain_lateral=gain_lateral,
            gain_heading=gain_heading,
            max_yaw_rate=max_yaw_rate,
            reach=reach,
        )

    def _choose(self, own, who, positions):
        dx = positions[:, 0] - own[0]
        slower = (dx > 0.0) & (dx <= self.reach) & (self.speeds[who] < self.speeds[self.agent_index])
        if not slower.any():
            return None
        m = int(np.flatnonzero(slower)[np.argmin(dx[slower])])
        return int(who[m]), int(self._lane(positions[m, 1]))
