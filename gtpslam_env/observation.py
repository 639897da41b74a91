"""What a vehicle observes: the observation layout, its spaces, and the flat ``Box`` form.

Every vehicle's observation at one step (``L`` landmarks, ``N`` vehicles, ``K`` the horizon,
``k`` the index of the state shown, 0 at reset; float64 unless noted):

================= ========== =====================================================================
key               shape      content
================= ========== =====================================================================
``state``         (3,)       the vehicle's own true state ``(px [m], py [m], θ [rad])``
``lane_target``   (3,)       ``(y_now [m], y_next [m], t_next [s])``: its lane target y at step ``k``
                             (what the reward's lane term charges), the target of its next change,
                             and the time until that change, ``(k_next − k)·dt``; with no change
                             left, ``y_next = y_now`` and ``t_next = (K − k)·dt`` (the time left)
``progress``      (1,)       ``k / K``: how far through the episode (0 at reset, 1 at the horizon)
``landmarks``     (L, 2)     its noisy ``(range [m], bearing [rad])`` return of landmark ``l`` (slot
                             ``l`` is landmark ``l``), zeros where there is no return
``landmarks_mask`` (L,)      1.0 where slot ``l`` holds a return (within ``sensing_range`` and
                             ``field_of_view``), else 0.0
``vehicles``      (N-1, 2)   the other vehicles' noisy planar positions in its frame,
                             ``R(θ)ᵀ (p_j − p)``, in index order, zeros where there is no return
``vehicles_mask`` (N-1,)     1.0 where that slot holds a return (that vehicle, and the observer, still
                             drive and it is within ``vehicle_sensing_range``/``vehicle_field_of_view``)
================= ========== =====================================================================

With ``config["observation"] = "dict"`` (the default) an observation is a ``Dict`` of these
keys. With ``"flat"`` it is one float32 ``Box`` of ``7 + 3·L + 3·(N−1)`` entries (76 by
default), the same space for every agent: the keys above in that order, each flattened in C
order, masks as 0.0/1.0::

    [ state(3) | lane_target(3) | progress(1) | landmarks(2L: r_0, β_0, r_1, β_1, …)
      | landmarks_mask(L) | vehicles(2(N−1): x, y of each) | vehicles_mask(N−1) ]

:func:`flat_layout` gives each key's slice, :func:`unflatten` turns a flat observation back
into the dict (so scripted agents work in both modes).

With ``config["ego_observation"] = "estimate"`` (and an online estimator), the observer's
``state`` and ``vehicles`` entries are computed from the online estimate of every vehicle's
state instead of the truth and the returns (:func:`estimated_entries`,
:func:`with_estimate`): its own estimated state, and every other vehicle's estimated
position in its estimated frame, ``R(θ̂)ᵀ (p̂_j − p̂)``, for every vehicle (the belief
exists where there is no return); ``vehicles_mask`` still marks the vehicles sensed at
that step. Masks are float64 0.0/1.0 boxes in the dict (``MultiBinary`` cannot have zero
entries, and a learner takes floats). Noisy values are unbounded (Gaussian noise);
``"state"`` is bounded by how far a vehicle can drive in the horizon.

Normalisation (``config["normalize_observation"]``, on by default, as highway-env's
observations are): every entry a policy is given is ``(value − offset) / scale``, with
constants from the config (:func:`normalization`; ``W = lanes_count·lane_width`` the road
width, ``y_c = (lanes_count − 1)·lane_width / 2`` the road's centre line, ``v`` the fastest
vehicle's speed):

================= ================================ ==========================================
key               offset                           scale
================= ================================ ==========================================
``state``         ``(road_length/2, y_c, 0)``      ``(road_length/2, W/2, π)``: the stretch
                                                   to ``[−1, 1]`` in x, the road's edges to
                                                   ±1 in y, heading ``[−π, π)`` to ``[−1, 1)``
``lane_target``   ``(y_c, y_c, 0)``                ``(W/2, W/2, K·dt)``
``progress``      0                                1 (already in ``[0, 1]``)
``landmarks``     0                                ``(R, π)``: ``R = sensing_range`` (the
                                                   road length when unlimited)
``vehicles``      0                                ``(D, W)``: ``D`` = 5 s of driving at
                                                   ``v`` (150 m by default, highway-env's
                                                   range), or ``vehicle_sensing_range`` if
                                                   shorter; lateral offsets to ±1 across the road
masks             0                                1
================= ================================ ==========================================

On a ring (``road_shape="ring"``, radius ``R_ring``) the position entries of ``state`` are
taken about the ring's centre ``(0, R_ring)`` and scaled by ``R_ring`` (the ring to the unit
circle), and the landmark range, if unlimited, by the ring's diameter; ``lane_target`` holds
lateral offsets on every road, so it is scaled as above.

The observation spaces' bounds are scaled alike. With ``normalize_observation = False``
entries are in metres, radians and seconds. :func:`physical` turns an observation (dict or
flat, either units) back into a dict in metres and radians: the scripted drivers of
:mod:`agents` read it. The simulator's :class:`SensorFrame` keeps the physical arrays
(the renderer draws them) and the normalised ones beside them.

This module does not import highway-env.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from gymnasium import spaces

from gtpslam_env import sensors
from gtpslam_env.angles import wrap_angle
from gtpslam_env.config import horizon, vehicle_speeds

OBSERVATION_KEYS = (
    "state",
    "lane_target",
    "progress",
    "landmarks",
    "landmarks_mask",
    "vehicles",
    "vehicles_mask",
)


@dataclass(frozen=True)
class SensorFrame:
    """Every vehicle's observation at one step, batched over vehicles (first axis).

    Arrays are never overwritten by later steps (fresh each step, or rows of per-episode
    tables), so a vehicle's observation (views into them) stays as it was. ``flat`` holds the
    flat observations ``(N, D)`` float32 when the config asks for them, else ``None``.
    """

    state: np.ndarray  # (N, 3)
    lane_target: np.ndarray  # (N, 3)
    progress: np.ndarray  # (N, 1)
    landmarks: np.ndarray  # (N, L, 2)
    landmarks_mask: np.ndarray  # (N, L) float64 0/1
    vehicles: np.ndarray  # (N, N-1, 2)
    vehicles_mask: np.ndarray  # (N, N-1) float64 0/1
    flat: np.ndarray | None = None  # (N, D) float32
    # the keys as a policy gets them (normalised, :func:`normalization`), batched like the fields
    # above; None: the fields themselves (config["normalize_observation"] off)
    scaled: Mapping[str, np.ndarray] | None = None

    def physical_observation(self, i: int) -> dict[str, np.ndarray]:
        """Vehicle ``i``'s observation dict in metres and radians (views into the frame)."""
        return {key: getattr(self, key)[i] for key in OBSERVATION_KEYS}

    def observation(self, i: int) -> dict[str, np.ndarray]:
        """Vehicle ``i``'s observation dict as a policy gets it (normalised with
        ``config["normalize_observation"]``; views into the frame)."""
        if self.scaled is None:
            return self.physical_observation(i)
        return {key: self.scaled[key][i] for key in OBSERVATION_KEYS}


@dataclass(frozen=True)
class Normalization:
    """The observation's affine scaling: ``normalised = (physical − offset) / scale`` per key.

    ``offset`` and ``scale`` map the scaled keys (``state``, ``lane_target``, ``landmarks``,
    ``vehicles``) to arrays of the key's last axis, so one :class:`Normalization` applies to one
    vehicle's entries and to batches alike; the other keys (``progress``, the masks) are already
    in ``[0, 1]`` and pass unchanged. Built by :func:`normalization`.
    """

    offset: Mapping[str, np.ndarray]
    scale: Mapping[str, np.ndarray]

    @functools.cached_property
    def _centred(self) -> frozenset[str]:
        # keys whose offset is all zero: ``v − 0`` is ``v`` exactly, so they are only divided
        return frozenset(k for k, off in self.offset.items() if not np.any(off))

    def apply(self, parts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The normalised entries of ``parts`` (physical; any of the keys, any leading axes): new arrays."""
        scale, offset, centred = self.scale, self.offset, self._centred
        return {
            k: (_by_column(v, None if k in centred else offset[k], scale[k], False) if k in scale else v)
            for k, v in parts.items()
        }

    def invert(self, parts: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The physical entries (metres, radians, seconds) of normalised ``parts``: new arrays."""
        return {
            k: _by_column(np.asarray(v, dtype=float), self.offset[k], self.scale[k], True) if k in self.scale else v
            for k, v in parts.items()
        }


_COLUMNS_FROM = 4096  # entries from which _by_column takes the columns one at a time (measured crossover ~2,500)


def _by_column(v: np.ndarray, offset: np.ndarray | None, scale: np.ndarray, invert: bool) -> np.ndarray:
    """``(v − offset) / scale`` (``offset`` ``None``: ``v / scale``), or with ``invert`` ``v · scale + offset``,
    over ``v``'s last axis (of 2 or 3 entries). A large array of three or more axes (a batch of worlds' returns)
    is taken one column at a time: the same operations on each entry as the broadcast expression, but NumPy's
    inner loop runs along the column instead of over the 2 entries of the last axis (4× faster on 1,024 worlds'
    landmark returns); anything smaller, where the extra calls cost more, takes the broadcast expression."""
    v = np.asarray(v)
    if v.ndim < 3 or v.size < _COLUMNS_FROM or v.shape[-1] != np.shape(scale)[-1]:
        if invert:
            return v * scale + offset
        return v / scale if offset is None else (v - offset) / scale
    out = np.empty(v.shape, dtype=np.result_type(v, scale))
    for c in range(v.shape[-1]):
        column, target = v[..., c], out[..., c]
        if invert:
            np.multiply(column, scale[c], out=target)
            np.add(target, offset[c], out=target)
        elif offset is None:
            np.divide(column, scale[c], out=target)
        else:
            np.subtract(column, offset[c], out=target)
            np.divide(target, scale[c], out=target)
    return out


def normalization(config: Mapping[str, Any]) -> Normalization:
    """The observation's scaling constants for a validated config (see the module docstring's
    table), whether or not ``config["normalize_observation"]`` applies them."""
    lanes, width = int(config["lanes_count"]), float(config["lane_width"])
    half_road, centre = lanes * width / 2.0, (lanes - 1) * width / 2.0
    if config.get("road_shape", "straight") == "ring":  # the ring's centre (0, R) and radius
        radius = float(config["ring_radius"])
        position_offset, position_scale, extent = np.array([0.0, radius]), np.array([radius, radius]), 2.0 * radius
    else:  # along the road from its middle; across it from its centre line, the edges at ±1
        half_length = float(config["road_length"]) / 2.0
        position_offset, position_scale = np.array([half_length, centre]), np.array([half_length, half_road])
        extent = float(config["road_length"])
    sensing = config["sensing_range"]
    landmark_range = float(extent if sensing is None else sensing)
    vehicle_range = 5.0 * float(vehicle_speeds(config).max())
    if config["vehicle_sensing_range"] is not None:
        vehicle_range = min(vehicle_range, float(config["vehicle_sensing_range"]))
    return Normalization(
        offset={
            "state": np.array([*position_offset, 0.0]),
            "lane_target": np.array([centre, centre, 0.0]),
            "landmarks": np.zeros(2),
            "vehicles": np.zeros(2),
        },
        scale={
            "state": np.array([*position_scale, math.pi]),
            "lane_target": np.array([half_road, half_road, horizon(config) * float(config["dt"])]),
            "landmarks": np.array([landmark_range, math.pi]),
            "vehicles": np.array([vehicle_range, 2.0 * half_road]),
        },
    )


def active_normalization(config: Mapping[str, Any]) -> Normalization | None:
    """:func:`normalization` of a config with ``normalize_observation`` on, else ``None`` (also for
    a config saved before the key existed: its observations were physical)."""
    return normalization(config) if config.get("normalize_observation", False) else None


def physical(observation: Mapping[str, np.ndarray] | np.ndarray, config: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """An observation of ``config`` (the dict or the flat vector, normalised or not, as the
    config has it) as a dict in metres, radians and seconds (new arrays where scaled)."""
    parts = unflatten(observation, config) if isinstance(observation, np.ndarray) else dict(observation)
    norm = active_normalization(config)
    return parts if norm is None else norm.invert(parts)


def flatten_frame(parts: Mapping[str, np.ndarray], layout: Mapping[str, tuple[slice, tuple[int, ...]]]) -> np.ndarray:
    """The flat observations ``(N, D)`` float32 of every vehicle, from the batched keys and
    :func:`flat_layout`."""
    n = parts["state"].shape[0]
    out = np.empty((n, next(reversed(layout.values()))[0].stop), dtype=np.float32)
    for key, (s, _shape) in layout.items():
        out[:, s] = parts[key].reshape(n, -1)
    return out


def observation_spaces(config: Mapping[str, Any]) -> dict[str, spaces.Box]:
    """The component spaces of one vehicle's observation (the dict form) for a validated config
    (their bounds normalised with ``config["normalize_observation"]``)."""
    n = len(config["start_lanes"])
    n_landmarks = int(config["landmarks_count"])
    k = horizon(config)
    reach = k * float(vehicle_speeds(config).max()) * config["dt"] + 50.0
    offsets = np.asarray(config["start_offsets"], dtype=float)
    top = (config["lanes_count"] - 1) * config["lane_width"]
    state_low = np.array([offsets.min() - reach, -reach, -math.pi])
    state_high = np.array([offsets.max() + reach, top + reach, math.pi])
    lm_low = np.tile([-np.inf, -math.pi], (n_landmarks, 1))
    lm_high = np.tile([np.inf, math.pi], (n_landmarks, 1))
    bounds = {
        "state": (state_low, state_high),
        "lane_target": (np.array([-np.inf, -np.inf, 0.0]), np.array([np.inf, np.inf, k * config["dt"]])),
        "progress": (np.zeros(1), np.ones(1)),
        "landmarks": (lm_low, lm_high),
        "landmarks_mask": (np.zeros(n_landmarks), np.ones(n_landmarks)),
        "vehicles": (np.full((n - 1, 2), -np.inf), np.full((n - 1, 2), np.inf)),
        "vehicles_mask": (np.zeros(n - 1), np.ones(n - 1)),
    }
    norm = active_normalization(config)
    if norm is not None:
        low = norm.apply({key: lo for key, (lo, _) in bounds.items()})
        high = norm.apply({key: hi for key, (_, hi) in bounds.items()})
        bounds = {key: (low[key], high[key]) for key in bounds}
    return {key: spaces.Box(lo, hi, dtype=np.float64) for key, (lo, hi) in bounds.items()}


def flat_layout(config: Mapping[str, Any]) -> dict[str, tuple[slice, tuple[int, ...]]]:
    """Each key's ``(slice, shape)`` in the flat observation of a validated config."""
    parts = observation_spaces(config)
    layout, start = {}, 0
    for key in OBSERVATION_KEYS:
        shape = parts[key].shape
        size = int(np.prod(shape))
        layout[key] = (slice(start, start + size), shape)
        start += size
    return layout


def flat_space(config: Mapping[str, Any]) -> spaces.Box:
    """The flat observation space (float32 ``Box``, the same for every agent) of a validated config."""
    parts = observation_spaces(config)
    low = np.concatenate([np.broadcast_to(parts[k].low, parts[k].shape).reshape(-1) for k in OBSERVATION_KEYS])
    high = np.concatenate([np.broadcast_to(parts[k].high, parts[k].shape).reshape(-1) for k in OBSERVATION_KEYS])
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)


def observation_space(config: Mapping[str, Any]) -> spaces.Space:
    """One vehicle's observation space: the ``Dict`` or, with ``config["observation"] == "flat"``, the flat ``Box``."""
    if config["observation"] == "flat":
        return flat_space(config)
    return spaces.Dict(observation_spaces(config))


def unflatten(observation: np.ndarray, config: Mapping[str, Any]) -> dict[str, np.ndarray]:
    """The observation dict of a flat observation ``(D,)``, or of a batch ``(..., D)`` (then each
    entry has the leading axes too; views into it where the layout allows; masks as floats)."""
    flat = np.asarray(observation)
    layout = flat_layout(config)
    size = next(reversed(layout.values()))[0].stop
    if flat.ndim < 1 or flat.shape[-1] != size:
        raise ValueError(f"a flat observation has shape ({size},) for this config: got {flat.shape}")
    lead = flat.shape[:-1]
    return {key: flat[..., s].reshape(*lead, *shape) for key, (s, shape) in layout.items()}


def lane_target_table(lane_targets: np.ndarray, dt: float) -> np.ndarray:
    """The ``lane_target`` entries ``(K+1, N, 3)`` of every step from the lane targets ``(N, K+1)``.

    Computed once per episode (at reset); a step's observation is one row.
    """
    targets = np.asarray(lane_targets, dtype=float)
    n, k1 = targets.shape
    k_max = k1 - 1
    steps = np.arange(k1)
    # first step j > k whose target differs from step j-1 (k_max + 1: none)
    change = np.where(targets[:, 1:] != targets[:, :-1], steps[1:], k_max + 1)  # (N, K)
    change = np.concatenate([change, np.full((n, 1), k_max + 1)], axis=1)  # (N, K+1), entry k: changes at j >= k+1
    nxt = np.minimum.accumulate(change[:, ::-1], axis=1)[:, ::-1]
    none = nxt > k_max
    table = np.empty((k1, n, 3))
    table[:, :, 0] = targets.T
    table[:, :, 1] = np.where(none, targets, np.take_along_axis(targets, np.minimum(nxt, k_max), axis=1)).T
    table[:, :, 2] = (np.where(none, k_max, nxt) - steps).T * dt
    return table


def progress_table(horizon_steps: int, n: int) -> np.ndarray:
    """The ``progress`` entries ``(K+1, N, 1)``: ``k / K`` at every step, for each of ``n`` vehicles."""
    k = np.arange(horizon_steps + 1, dtype=float) / horizon_steps
    return np.repeat(k[:, None, None], n, axis=1)


def estimated_entries(states: np.ndarray, i: int) -> dict[str, np.ndarray]:
    """Vehicle ``i``'s ``state`` ``(3,)`` and ``vehicles`` ``(N-1, 2)`` entries computed from
    estimated states ``(N, 3)``: its own state (heading wrapped to ``[-π, π)``) and the other
    vehicles' positions in its frame, in index order (:func:`gtpslam_env.sensors.relative_position`)."""
    states = np.asarray(states, dtype=float)
    n = states.shape[0]
    if states.shape != (n, 3) or not 0 <= i < n:
        raise ValueError(f"estimated states must be (N, 3) with vehicle {i} among them: got shape {states.shape}")
    own = states[i].copy()
    own[2] = wrap_angle(own[2])
    others = np.array([j for j in range(n) if j != i], dtype=np.int64)
    return {"state": own, "vehicles": sensors.relative_position(own, states[others])}


def with_estimate(
    observation: Mapping[str, np.ndarray] | np.ndarray,
    states: np.ndarray,
    i: int,
    layout: Mapping[str, tuple[slice, tuple[int, ...]]] | None = None,
    norm: Normalization | None = None,
) -> dict[str, np.ndarray] | np.ndarray:
    """Vehicle ``i``'s observation with ``state`` and ``vehicles`` from estimated states ``(N, 3)``
    (:func:`estimated_entries`, normalised by ``norm`` if given, as ``observation`` is); a new
    dict, or with ``layout`` (:func:`flat_layout`) a new flat float32 row. ``observation`` itself
    is left as it was."""
    entries = estimated_entries(states, i)
    if norm is not None:
        entries = norm.apply(entries)
    if layout is None:
        return {**observation, **entries}
    flat = np.array(observation, dtype=np.float32, copy=True)
    for key, value in entries.items():
        flat[layout[key][0]] = value.reshape(-1)
    return flat
