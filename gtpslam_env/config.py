"""Configuration: ``default_config()`` and its validation.

Users override any key through ``gym.make(..., config={...})`` or
``gtpslam_env.parallel_env(config={...})``. Unknown keys and bad values raise
:class:`ConfigError`, which names the key, the value and what was expected.
"""

from __future__ import annotations

import copy
import difflib
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from gtpslam_env.scenarios import DEFAULT_SCENARIO, PER_VEHICLE_KEYS, SCENARIOS, TASKS, task_defaults
from gtpslam_env.scenarios import defaults as scenario_defaults


class ConfigError(ValueError):
    """An invalid configuration key or value."""


def default_config() -> dict[str, Any]:
    """The default configuration: the 4-vehicle, 1 km highway scenario of the paper."""
    return {
        # the scenario whose defaults sit between these and the user's keys (gtpslam_env.scenarios)
        "scenario": "highway",
        # an RL task on the scenario's road (gtpslam_env.scenarios.TASKS), a layer on top of the
        # scenario's defaults; None: the scenario as it is
        "task": None,
        # --- road and vehicles ---------------------------------------------------
        "road_length": 1000.0,  # [m]
        "lanes_count": 3,
        "lane_width": 4.0,  # [m]
        # x [m] where lane 0 ends (an on-ramp: off the road beyond it); None: every lane runs on
        "ramp_end": None,
        # the road's shape (gtpslam_env.road): "straight" (along +x) or "ring" (a closed circle,
        # lane 0's centre of radius ring_radius, driven counter-clockwise for ``laps`` laps)
        "road_shape": "straight",
        "ring_radius": 120.0,  # [m] of the ring's reference line (lane 0's centre); ring only
        "laps": 2.0,  # laps of the ring the horizon covers (None horizon); ring only
        "speed": 30.0,  # [m/s], constant (Dubins); every vehicle's unless ``speeds`` is set
        "speeds": None,  # [m/s] one constant speed per vehicle; None: every vehicle at ``speed``
        "dt": 0.2,  # [s], simulation and policy period (5 Hz)
        "max_yaw_rate": 0.5,  # [rad/s], bound of the yaw-rate action
        "horizon": None,  # steps K; None: the steps that cover road_length (166)
        # --- the scenario: one entry per vehicle, vehicle_0 is the ego -----------
        "start_lanes": [1, 0, 2, 1],
        "start_offsets": [20.0, 31.0, 10.0, 0.0],  # initial x [m]
        # lane changes asked for during the episode: [vehicle, step, target lane]
        "lane_changes": [[0, 40, 0], [1, 40, 1], [2, 90, 1], [3, 95, 2]],
        "initial_state_std": [1.0, 0.2, 0.01],  # seeded perturbation σ (x, y, θ)
        # --- landmarks -----------------------------------------------------------
        "landmarks_count": 20,
        "landmark_offset_range": [2.0, 8.0],  # distance beyond the road edge [m]
        "landmark_jitter": 15.0,  # seeded jitter of the even x spacing [m]
        # --- sensors -------------------------------------------------------------
        "noise_std": 0.1,  # the benchmark's single noise level σ
        "bearing_scale": 0.01,  # σ_bearing = σ · bearing_scale [rad]
        "sensing_range": 100.0,  # [m]; None: every landmark at every step (paper)
        "field_of_view": None,  # [rad] centred on the heading; None: 360°
        "vehicle_sensing_range": None,  # [m] of inter-vehicle returns; None: unlimited (paper)
        "vehicle_field_of_view": None,  # [rad] full angle centred on the heading; None: 360° (paper)
        "observer": 0,  # the vehicle whose returns an estimator is given
        # σ [rad/s] of ego odometry: each vehicle's own applied yaw rates plus this noise are
        # measurements of its controls; None: no odometry (the paper's setting)
        "ego_odometry_std": None,
        # --- the world differs from what an estimator is told --------------------
        "process_noise_std": [0.02, 0.02, 1e-4],  # per step (x, y, θ); zeros: off
        "known_initial_states": "ego",  # "ego" | "all"
        "driver_lane_offset_std": 0.0,  # hidden per-driver lane offset σ [m]
        "driver_weight_std": 0.0,  # hidden per-driver log-scale σ of the weights
        # --- the game's cost weights (standard deviations) ------------------------
        "sigma_lane": 1.0,  # [m]
        "sigma_heading": 0.1,  # [rad]
        "sigma_control": 0.03,  # [rad/s]
        "sigma_dynamics": [3e-4, 3e-4, 3e-5],  # (x [m], y [m], θ [rad])
        "sigma_interaction": 0.05,  # [1/m], on b = 1/distance
        # the traffic extensions of the game (gtpslam_env.game; off in the paper's highway):
        # proximity: [a, b] semi-axes [m] (along, across the road) of the safety ellipse; None: off
        "proximity": None,
        "sigma_proximity": 0.05,  # σ_p of the hinge max(0, 1 − e)
        # contact: [a_c, b_c] semi-axes [m] of the contact ellipse (the two footprints plus a margin) of the
        # barrier max(0, 1/c − 1)/σ_c, zero outside it and unbounded at full overlap; None: off
        "contact": None,
        "sigma_contact": 0.01,  # σ_c of the contact barrier (the suite's, gtpslam_env.scenarios.CONTACT)
        "road_margin": None,  # [m] the road term keeps each centre this far inside the edges; None: off
        "sigma_road": 0.1,  # [m]
        # road_barrier: [w, σ_rb, δ] [m] of the road barrier max(0, w/e − 1)/σ_rb added to the road term (e the
        # centre's distance to the nearer road edge: zero while e >= w; below e = δ continued along its tangent;
        # gtpslam_env.game, scenarios.ROAD_BARRIER), in the world and the told game alike; needs road_margin;
        # None: off (the hinge alone)
        "road_barrier": None,
        # the drivers' longitudinal control (gtpslam_env.dynamics.LONGITUDINAL): "constant" (each at its own
        # constant speed, the paper's) or "acceleration" (the speed channel: each control is (ω_k, v_k), the
        # game charges (v_k − v_pref)/σ_speed and ((v_k − v_{k−1})/dt)/σ_accel; the world's speeds are states,
        # every action is (yaw rate, acceleration); the batched worlds and the estimators refuse it:
        # docs/environments/scenarios.md)
        "longitudinal": "constant",
        "sigma_speed": 1.0,  # [m/s] of the speed tracking (the speed channel)
        "sigma_accel": 1.0,  # [m/s²] of the acceleration (the speed channel)
        # the world's speed channel: each vehicle's speed stays in [v_min, v_max] [m/s] (no reversing on a
        # highway; 40 m/s = 144 km/h, 5 m/s above the suite's fastest driver), and each action's acceleration
        # in ±max_acceleration [m/s²] (8 m/s², about 0.8 g: a car's full braking on dry asphalt)
        "speed_bounds": [0.0, 40.0],
        "max_acceleration": 8.0,
        # --- the front ends ------------------------------------------------------
        "opponent": "feedback",  # policy of the non-ego vehicles (Gymnasium); see gtpslam_env.opponents
        "opponent_options": {},
        "estimator": None,  # name of an estimator run at the episode's end
        "estimator_options": {},
        # name of an online estimator (estimators.names(kind="online")) run during the episode on the
        # observer's returns; each step's info carries its estimate (info[...]["estimate"])
        "online_estimator": None,
        "online_estimator_options": {},
        "ego_observation": "true",  # "true" | "estimate": the observer's state/vehicles entries from the estimate
        "terminate_on_collision": True,
        "terminate_off_road": True,
        "observation": "dict",  # "dict" | "flat": one Box per agent (gtpslam_env.observation)
        # scale every observation entry to about [-1, 1] by constants of the config (as highway-env
        # does; gtpslam_env.observation.normalization); False: metres, radians and seconds
        "normalize_observation": True,
        # --- the RL reward (gtpslam_env.reward) -----------------------------------
        "reward_progress_weight": 1.0,  # per step-length v·dt of progress along the road
        "reward_cost_weight": 0.5,  # bound of the stage-cost term w_c · c/(c + c_half)
        "reward_cost_scale": 10.0,  # c_half: the stage cost that is charged w_c / 2
        "collision_penalty": 50.0,  # charged at the step of a collision
        "off_road_penalty": 50.0,  # charged at a step with the centre off the road
        "screen_width": 900,
        "screen_height": 220,
        "scaling": 5.0,  # rendering pixels per metre
        "render_fps": 5,
    }


def _number(lo: float | None = None, hi: float | None = None, *, strict_lo: bool = False):
    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            return "a number"
        if not math.isfinite(value):
            return "a finite number"
        if lo is not None and (value <= lo if strict_lo else value < lo):
            return f"a number {'>' if strict_lo else '>='} {lo}"
        if hi is not None and value > hi:
            return f"a number <= {hi}"
        return None

    return check


def _integer(lo: int, hi: int | None = None):
    def check(value: Any) -> str | None:
        if isinstance(value, bool) or not isinstance(value, int):
            return "an integer"
        if value < lo or (hi is not None and value > hi):
            return f"an integer in [{lo}, {hi if hi is not None else '∞'}]"
        return None

    return check


def _optional(check: Callable[[Any], str | None]):
    def wrapped(value: Any) -> str | None:
        if value is None:
            return None
        msg = check(value)
        return None if msg is None else f"None or {msg}"

    return wrapped


def _road_barrier(value) -> str | None:
    ok = (
        isinstance(value, (list, tuple))
        and len(value) == 3
        and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    )
    if ok and 0.0 < value[2] < value[0] and value[1] > 0.0:
        return None
    return "a list [w, σ_rb, δ] of finite numbers [m] with w > δ > 0 and σ_rb > 0"


def _vector(length: int, lo: float = 0.0):
    def check(value: Any) -> str | None:
        if not isinstance(value, (list, tuple)) or len(value) != length:
            return f"a list of {length} numbers >= {lo}"
        for v in value:
            if _number(lo)(v) is not None:
                return f"a list of {length} finite numbers >= {lo}"
        return None

    return check


def _choice(*options: Any):
    def check(value: Any) -> str | None:
        return None if value in options else "one of " + ", ".join(repr(o) for o in options)

    return check


def _string_or_none(value: Any) -> str | None:
    return None if value is None or isinstance(value, str) else "None or a registered name"


def _mapping(value: Any) -> str | None:
    return None if isinstance(value, Mapping) else "a dict of options"


def _boolean(value: Any) -> str | None:
    return None if isinstance(value, bool) else "True or False"


def _per_vehicle_numbers(value: Any) -> str | None:
    if not isinstance(value, (list, tuple)) or not value:
        return "a non-empty list with one entry per vehicle"
    for v in value:
        if _number()(v) is not None:
            return "a list of finite numbers, one per vehicle"
    return None


def _per_vehicle_speeds(value: Any) -> str | None:
    if not isinstance(value, (list, tuple)) or not value:
        return "a non-empty list of speeds [m/s], one per vehicle"
    for v in value:
        if _number(0.0, strict_lo=True)(v) is not None:
            return "a list of finite speeds > 0 [m/s], one per vehicle"
    return None


def _per_vehicle_lanes(value: Any) -> str | None:
    if not isinstance(value, (list, tuple)) or not value:
        return "a non-empty list of lane indices, one per vehicle"
    for v in value:
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            return "a list of lane indices (integers >= 0), one per vehicle"
    return None


def _lane_changes(value: Any) -> str | None:
    expected = "a list of [vehicle, step, lane] triples of integers >= 0"
    if not isinstance(value, (list, tuple)):
        return expected
    for entry in value:
        if not isinstance(entry, (list, tuple)) or len(entry) != 3:
            return expected
        if any(isinstance(v, bool) or not isinstance(v, int) or v < 0 for v in entry):
            return expected
    return None


def _range_pair(value: Any) -> str | None:
    if _vector(2)(value) is not None or value[0] > value[1]:
        return "a list [low, high] of numbers with 0 <= low <= high"
    return None


_CHECKS: dict[str, Callable[[Any], str | None]] = {
    "scenario": lambda value: None if isinstance(value, str) else "a scenario name",
    "task": _optional(lambda value: None if value in TASKS else "one of " + ", ".join(repr(t) for t in TASKS)),
    "road_length": _number(50.0),
    "ramp_end": _optional(_number(0.0, strict_lo=True)),
    "road_shape": lambda value: None if value in ("straight", "ring") else "'straight' or 'ring'",
    "ring_radius": _number(20.0),
    "laps": _number(0.0, strict_lo=True),
    "lanes_count": _integer(1, 10),
    "lane_width": _number(0.0, strict_lo=True),
    "speed": _number(0.0, strict_lo=True),
    "speeds": _optional(_per_vehicle_speeds),
    "dt": _number(0.0, 1.0, strict_lo=True),
    "max_yaw_rate": _number(0.0, strict_lo=True),
    "horizon": _optional(_integer(1, 100_000)),
    "start_lanes": _per_vehicle_lanes,
    "start_offsets": _per_vehicle_numbers,
    "lane_changes": _lane_changes,
    "initial_state_std": _vector(3),
    "landmarks_count": _integer(0, 10_000),
    "landmark_offset_range": _range_pair,
    "landmark_jitter": _number(0.0),
    "noise_std": _number(0.0, strict_lo=True),
    "bearing_scale": _number(0.0, strict_lo=True),
    "sensing_range": _optional(_number(0.0, strict_lo=True)),
    "field_of_view": _optional(_number(0.0, 2 * math.pi, strict_lo=True)),
    "vehicle_sensing_range": _optional(_number(0.0, strict_lo=True)),
    "vehicle_field_of_view": _optional(_number(0.0, 2 * math.pi, strict_lo=True)),
    "observer": _integer(0),
    "ego_odometry_std": _optional(_number(0.0, strict_lo=True)),
    "process_noise_std": _vector(3),
    "known_initial_states": _choice("ego", "all"),
    "driver_lane_offset_std": _number(0.0),
    "driver_weight_std": _number(0.0),
    "sigma_lane": _number(0.0, strict_lo=True),
    "sigma_heading": _number(0.0, strict_lo=True),
    "sigma_control": _number(0.0, strict_lo=True),
    "sigma_dynamics": _vector(3, lo=1e-12),
    "sigma_interaction": _number(0.0, strict_lo=True),
    "proximity": _optional(_vector(2, lo=1e-3)),
    "sigma_proximity": _number(0.0, strict_lo=True),
    "contact": _optional(_vector(2, lo=1e-3)),
    "sigma_contact": _number(0.0, strict_lo=True),
    "road_margin": _optional(_number(0.0)),
    "sigma_road": _number(0.0, strict_lo=True),
    "road_barrier": _optional(_road_barrier),
    "longitudinal": _choice("constant", "acceleration"),
    "sigma_speed": _number(0.0, strict_lo=True),
    "sigma_accel": _number(0.0, strict_lo=True),
    "speed_bounds": lambda value: (
        "a list [v_min, v_max] of speeds [m/s] with 0 <= v_min < v_max"
        if _vector(2)(value) is not None or not value[0] < value[1]
        else None
    ),
    "max_acceleration": _number(0.0, strict_lo=True),
    "opponent": _string_or_none,
    "opponent_options": _mapping,
    "estimator": _string_or_none,
    "estimator_options": _mapping,
    "online_estimator": _string_or_none,
    "online_estimator_options": _mapping,
    "ego_observation": _choice("true", "estimate"),
    "terminate_on_collision": _boolean,
    "terminate_off_road": _boolean,
    "observation": _choice("dict", "flat"),
    "normalize_observation": _boolean,
    "reward_progress_weight": _number(0.0),
    "reward_cost_weight": _number(0.0),
    "reward_cost_scale": _number(0.0, strict_lo=True),
    "collision_penalty": _number(0.0),
    "off_road_penalty": _number(0.0),
    "screen_width": _integer(16, 10_000),
    "screen_height": _integer(16, 10_000),
    "scaling": _number(0.0, strict_lo=True),
    "render_fps": _integer(1, 1000),
}


def scenario_config(name: str, task: str | None = None) -> dict[str, Any]:
    """:func:`default_config` with scenario ``name``'s defaults on top (:mod:`gtpslam_env.scenarios`),
    and task ``task``'s on top of those (a task of that scenario; ``None``: none)."""
    if not isinstance(name, str) or name not in SCENARIOS:
        raise ConfigError(
            f"config['scenario'] = {name!r} is invalid: expected one of {', '.join(repr(s) for s in SCENARIOS)}"
        )
    config = default_config()
    config.update(scenario_defaults(name))
    config["scenario"] = name
    if task is not None:
        if not isinstance(task, str) or task not in TASKS:
            raise ConfigError(
                f"config['task'] = {task!r} is invalid: expected None or one of {', '.join(repr(t) for t in TASKS)}"
            )
        if TASKS[task].scenario != name:
            raise ConfigError(
                f"config['task'] = {task!r} is a task of scenario {TASKS[task].scenario!r}, but config['scenario'] "
                f"= {name!r}: leave the scenario out or name {TASKS[task].scenario!r}"
            )
        config.update(task_defaults(task))
        config["task"] = task
    return config


def validate_config(overrides: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """Merge ``overrides`` into the defaults of their ``scenario`` (default ``"highway"``: just
    :func:`default_config`) and validate the result.

    Speeds: ``speeds`` (one per vehicle) wins over ``speed``. A ``speed`` that differs from the
    scenario's means every vehicle at that speed: given without ``speeds`` it replaces the
    scenario's ``speeds``; given with ``speeds`` every entry must equal it. Validating a
    validated config returns it unchanged.

    Raises :class:`ConfigError` naming the first unknown key (with the closest known
    key), bad value (with what was expected), unknown scenario (with the choices), or a key
    that contradicts the scenario's others (a ``speeds`` or ``start_offsets`` list whose
    length is not the scenario's number of vehicles).
    """
    if overrides is None:
        return default_config()
    if not isinstance(overrides, Mapping):
        raise ConfigError(f"config must be a dict, got {type(overrides).__name__}: {overrides!r}")
    task = overrides.get("task")
    default_name = TASKS[task].scenario if isinstance(task, str) and task in TASKS else DEFAULT_SCENARIO
    name = overrides.get("scenario", default_name)
    config = scenario_config(name, task)
    layer_speed = config["speed"]
    for key, value in overrides.items():
        if key not in config:
            close = difflib.get_close_matches(str(key), list(config), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ConfigError(f"unknown config key {key!r}{hint} (known keys: {', '.join(sorted(config))})")
        config[key] = copy.deepcopy(value)
    if config["opponent"] in OPPONENT_ALIASES:
        import warnings

        old = config["opponent"]
        config["opponent"] = OPPONENT_ALIASES[old]
        warnings.warn(
            f"config['opponent'] = {old!r} is now {config['opponent']!r} (one name per driver behaviour: "
            "open-loop, feedback, receding); the old name goes in a later release",
            DeprecationWarning,
            stacklevel=2,
        )
    for key, check in _CHECKS.items():
        expected = check(config[key])
        if expected is not None:
            raise ConfigError(f"config[{key!r}] = {config[key]!r} is invalid: expected {expected}")
    if "speed" in overrides and config["speed"] != layer_speed:
        given = overrides.get("speeds")
        if given is None:
            config["speeds"] = None
        elif any(s != config["speed"] for s in given):
            raise ConfigError(
                f"config['speed'] = {config['speed']!r} and config['speeds'] = {given!r} disagree: give one speed "
                "for every vehicle, or per-vehicle speeds (with speed left at its default)"
            )
    try:
        _check_consistency(config)
    except ConfigError as exc:
        if name == DEFAULT_SCENARIO:
            raise
        keys = ", ".join(k for k in (*PER_VEHICLE_KEYS, "lane_changes") if k not in overrides)
        raise ConfigError(f"{exc} (scenario {name!r} sets {keys}: override them together)") from None
    return config


# the opponents' names before 0.2 (gtpslam_env.opponents): validate_config maps them to today's
OPPONENT_ALIASES = {"nash": "open-loop", "nash-feedback": "feedback", "nash-receding": "receding"}


def _check_consistency(config: dict[str, Any]) -> None:
    n = len(config["start_lanes"])
    if n < 1:
        raise ConfigError("config['start_lanes'] must name at least one vehicle")
    if config["longitudinal"] == "acceleration" and len(config.get("speeds") or ()) in (0, n):
        lo, hi = config["speed_bounds"]
        speeds = vehicle_speeds(config)
        outside = [i for i, v in enumerate(speeds.tolist()) if not lo <= v <= hi]
        if outside:
            raise ConfigError(
                f"config['speed_bounds'] = {list(config['speed_bounds'])!r} leaves out the speed of vehicle(s) "
                f"{outside} ({speeds[outside].tolist()} m/s): expected bounds that hold every vehicle's speed"
            )
    if len(config["start_offsets"]) != n:
        raise ConfigError(
            f"config['start_offsets'] has {len(config['start_offsets'])} entries but "
            f"config['start_lanes'] has {n}: expected one per vehicle"
        )
    lanes = config["lanes_count"]
    for lane in config["start_lanes"]:
        if lane >= lanes:
            raise ConfigError(f"config['start_lanes'] contains lane {lane}: expected a lane index in [0, {lanes - 1}]")
    for vehicle, _step, lane in config["lane_changes"]:
        if vehicle >= n:
            raise ConfigError(f"config['lane_changes'] names vehicle {vehicle}: expected an index in [0, {n - 1}]")
        if lane >= lanes:
            raise ConfigError(f"config['lane_changes'] asks for lane {lane}: expected a lane index in [0, {lanes - 1}]")
    speeds = config["speeds"]
    if speeds is not None and len(speeds) != n:
        raise ConfigError(
            f"config['speeds'] has {len(speeds)} entries but there are {n} vehicles (config['start_lanes']): "
            f"expected a list of {n} speeds"
        )
    ramp = config["ramp_end"]
    if config["road_shape"] == "ring":
        if ramp is not None:
            raise ConfigError(f"config['ramp_end'] = {ramp!r}: a ring road has no on-ramp, expected None")
        inner = config["ring_radius"] - (config["lanes_count"] - 0.5) * config["lane_width"]
        if inner <= 0.0:
            raise ConfigError(
                f"config['ring_radius'] = {config['ring_radius']!r} m cannot hold {config['lanes_count']} lanes of "
                f"{config['lane_width']} m inside it: expected a radius > {config['ring_radius'] - inner}"
            )
        v_max, inner_lane = (
            float(vehicle_speeds(config).max()),
            config["ring_radius"] - (lanes - 1) * config["lane_width"],
        )
        if v_max / inner_lane >= config["max_yaw_rate"]:
            raise ConfigError(
                f"config['max_yaw_rate'] = {config['max_yaw_rate']!r} rad/s cannot follow the ring: its inner lane at "
                f"{v_max} m/s needs {v_max / inner_lane:.3f} rad/s; expected a larger bound or radius"
            )
    if ramp is not None:
        if config["lanes_count"] < 2:
            raise ConfigError(f"config['ramp_end'] = {ramp!r} needs a road beside the ramp: expected lanes_count >= 2")
        for i, (lane, x) in enumerate(zip(config["start_lanes"], config["start_offsets"], strict=True)):
            if lane == 0 and x >= ramp:
                raise ConfigError(
                    f"vehicle {i} starts on the ramp (lane 0) at x = {x} beyond config['ramp_end'] = {ramp}: "
                    "expected ramp starts before the ramp's end"
                )
    if config["observer"] >= n:
        raise ConfigError(f"config['observer'] = {config['observer']} is invalid: expected an index in [0, {n - 1}]")
    if config["road_barrier"] is not None and config["road_margin"] is None:
        raise ConfigError(
            f"config['road_barrier'] = {config['road_barrier']!r} extends the road term, which is off "
            "(config['road_margin'] is None): set road_margin too, or road_barrier None"
        )
    if config["ego_observation"] == "estimate" and config["online_estimator"] is None:
        raise ConfigError(
            "config['ego_observation'] = 'estimate' needs an online estimator: set config['online_estimator'] "
            "to one of estimators.names(kind='online'), or use ego_observation 'true'"
        )


SUPPORTED_LONGITUDINAL = ("constant",)  # what the parts that call require_constant_speed model so far


def require_constant_speed(config: Mapping[str, Any], what: str) -> None:
    """Refuse a config whose drivers have the speed channel (``longitudinal = "acceleration"``) in
    ``what``, a part of the package that does not model it yet: a :class:`ConfigError` naming the option
    and what is supported, instead of a silently wrong answer."""
    value = config.get("longitudinal", "constant")
    if value not in SUPPORTED_LONGITUDINAL:
        raise ConfigError(
            f"config['longitudinal'] = {value!r} is not supported by {what} yet: expected one of "
            f"{', '.join(map(repr, SUPPORTED_LONGITUDINAL))} (the speed channel reaches the game, its Nash solve, "
            "the feedback drivers and the single-world envs: docs/environments/scenarios.md)"
        )


def vehicle_speeds(config: Mapping[str, Any]) -> np.ndarray:
    """Each vehicle's constant speed ``(N,)`` [m/s] of a validated config: ``speeds``, or ``speed`` for all."""
    if config.get("speeds") is not None:
        return np.asarray(config["speeds"], dtype=float)
    return np.full(len(config["start_lanes"]), float(config["speed"]))


def horizon(config: Mapping[str, Any]) -> int:
    """The number of steps K of an episode: the configured horizon or the steps covering the road
    (``road_length``; on a ring, ``laps`` laps of the reference line)."""
    if config["horizon"] is not None:
        return int(config["horizon"])
    if config.get("road_shape", "straight") == "ring":  # ``laps`` laps of the reference line
        return int(config["laps"] * 2.0 * math.pi * config["ring_radius"] // (config["speed"] * config["dt"]))
    return int(config["road_length"] // (config["speed"] * config["dt"]))
