"""Scenarios built many seeds at a time (:func:`gtpslam_env.scenario.make_scenarios`) and one at a time."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gtpslam_env.config import horizon, validate_config, vehicle_speeds
from gtpslam_env.game import Game, with_objectives
from gtpslam_env.road import road_frames
from gtpslam_env.scenario import (
    KEPT_STREAMS_FROM,
    STREAMS,
    ScenarioFactory,
    make_scenario,
    make_scenarios,
    random_streams,
    stream,
    stream_states,
    traffic_terms,
)

SEEDS = [0, 1, 7, 12345, 2**31 - 2, 2**40 + 3, *range(20, 26)]  # more than KEPT_STREAMS_FROM
VARIED = {"driver_lane_offset_std": 0.3, "driver_weight_std": 0.2}


def assert_same(a, b, path="scenario"):
    """Field for field, bit for bit (arrays: dtype, shape and bytes)."""
    if dataclasses.is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in dataclasses.fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{path}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), path
        assert (a.dtype, a.shape) == (b.dtype, b.shape), path
        assert a.tobytes() == b.tobytes(), path
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            assert_same(a[key], b[key], f"{path}[{key!r}]")
    else:
        assert type(a) is type(b) and a == b, (path, a, b)


@pytest.mark.parametrize("scenario", ["highway", "overtaking", "merge", "dense", "ring"])
@pytest.mark.parametrize("overrides", [{}, VARIED], ids=["nominal", "driver-variation"])
def test_the_batched_builder_gives_each_seed_its_own_scenario(scenario, overrides):
    """``make_scenarios(config, seeds)[i]`` is ``make_scenario(config, seeds[i])`` exactly: the same random
    streams in the same order, whatever the other seeds of the call (many seeds reseed kept generators, one
    seed builds NumPy's)."""
    config = validate_config({"scenario": scenario, **overrides})
    assert len(SEEDS) >= KEPT_STREAMS_FROM
    batch = make_scenarios(config, SEEDS)
    assert [sc.seed for sc in batch] == SEEDS
    for seed, sc in zip(SEEDS, batch, strict=True):
        assert_same(sc, make_scenario(config, seed), f"{scenario} seed {seed}")
    # another order and company: the same scenario per seed
    assert_same(make_scenarios(config, SEEDS[::-1])[-1], batch[0])
    # the seeds differ where the seed enters: landmarks and starts (and the hidden driver variation)
    assert not np.array_equal(batch[0].landmarks, batch[1].landmarks)
    assert not np.array_equal(batch[0].initial_states, batch[1].initial_states)
    if overrides:
        assert not np.array_equal(batch[0].true_game.lane_targets, batch[1].true_game.lane_targets)


@pytest.mark.parametrize("scenario", ["highway", "overtaking", "merge", "dense", "ring"])
@pytest.mark.parametrize("overrides", [{}, VARIED], ids=["nominal", "driver-variation"])
def test_each_seeds_games_are_what_the_game_constructor_gives(scenario, overrides):
    """The factory copies each seed's games from two games it built and checked once: they are, field for field,
    ``Game(...)`` of the config's objectives and the seed's starts with ``with_objectives`` of the seed's hidden
    variation (the driver stream's two draws), and ``Game``'s checks pass them unchanged."""
    config = validate_config({"scenario": scenario, **overrides})
    n, k = len(config["start_lanes"]), horizon(config)
    factory = ScenarioFactory(config)
    speeds, dt = vehicle_speeds(config), float(config["dt"])
    targets = factory.centers[factory.plan].astype(float)
    frames, control_ref = road_frames(factory.road, config["start_offsets"], targets, speeds, dt)
    curved = {} if frames is None else {"road_frames": frames, "control_ref": control_ref}
    common = dict(
        speed=speeds,
        dt=dt,
        lane_targets=targets,
        **{name: config[name] * np.ones(n) for name in ("sigma_lane", "sigma_heading", "sigma_control")},
        sigma_interaction=float(config["sigma_interaction"]),
        **traffic_terms(config, factory.road, factory.nominal, speeds, k),
        **curved,
    )
    for sc in factory.build(SEEDS):
        driver = random_streams(sc.seed, ("driver",))["driver"]
        offsets = driver.standard_normal(n) * config["driver_lane_offset_std"]
        log_scales = driver.standard_normal((n, 3)) * config["driver_weight_std"]
        true_game = Game(
            **common,
            sigma_dynamics=np.asarray(config["sigma_dynamics"], dtype=float),
            initial_states=sc.initial_states,
            initial_std=np.zeros((n, 3)),
        )
        assert_same(sc.true_game, with_objectives(true_game, offsets, log_scales), f"{scenario} {sc.seed} true")
        told = np.hypot(np.asarray(config["sigma_dynamics"]), np.asarray(config["process_noise_std"]))
        observed = np.arange(n) == config["observer"]
        nominal_game = Game(
            **common,
            sigma_dynamics=told,
            initial_states=np.where(observed[:, None], sc.initial_states, sc.nominal_initial_states),
            initial_std=np.where(observed[:, None], 0.0, factory.told_std),
        )
        assert_same(sc.nominal_game, nominal_game, f"{scenario} {sc.seed} nominal")
        for game in (sc.true_game, sc.nominal_game):
            assert_same(dataclasses.replace(game), game)


def test_the_batched_builder_shares_no_array_between_scenarios():
    """Changing one scenario's arrays in place leaves the others (and later builds) as they were."""
    config = validate_config()
    factory = ScenarioFactory(config)
    a, b = factory.build([3, 4])
    before = make_scenario(config, 4)
    for field in ("nominal_initial_states", "lane_plan", "lane_centers"):
        getattr(a, field)[...] = -1
    for field in ("lane_targets", "sigma_lane", "speed", "sigma_dynamics", "initial_std"):
        getattr(a.true_game, field)[...] = -1
        getattr(a.nominal_game, field)[...] = -1
    assert_same(b, before)
    assert_same(factory.build([4])[0], before)


def test_the_batched_builder_takes_any_seeds():
    config = validate_config()
    assert make_scenarios(config, []) == []
    fresh = make_scenarios(config, [None, None])  # OS entropy, as make_scenario(config, None)
    assert [sc.seed for sc in fresh] == [None, None]
    assert not np.array_equal(fresh[0].landmarks, fresh[1].landmarks)


@pytest.mark.parametrize("seed", [0, 5, 2**31 - 2])
def test_named_streams_are_the_spawned_ones(seed):
    """``random_streams(seed, names)`` builds only those streams, and they draw what the full set does."""
    everything = random_streams(seed)
    some = random_streams(seed, ("driver", "layout"))
    assert list(some) == ["layout", "driver"]  # STREAMS order
    for name in some:
        assert name in STREAMS
        np.testing.assert_array_equal(some[name].standard_normal(32), everything[name].standard_normal(32))


def test_stream_states_are_numpys():
    """The vectorised SeedSequence and PCG64 seeding give NumPy's states (and so its draws), for every stream,
    seeds across the 32-bit range and beyond it (NumPy's own path), many at a time and few."""
    rng = np.random.default_rng(0)
    seeds = [0, 1, 2**31 - 1, 2**32 - 1, 2**32, 2**64 + 5, *rng.integers(0, 2**32, 40).tolist()]
    for name in STREAMS:
        for chunk in (seeds, seeds[:3]):
            states = stream_states(chunk, name)
            assert len(states) == len(chunk)
            for seed, state in zip(chunk, states, strict=True):
                reference = stream(seed, name)
                assert state == reference.bit_generator.state, (name, seed)
                kept = np.random.Generator(np.random.PCG64(1))
                kept.bit_generator.state = state
                np.testing.assert_array_equal(kept.standard_normal(16), reference.standard_normal(16))


@pytest.mark.parametrize("scenario", ["highway", "overtaking", "merge", "dense", "ring"])
@pytest.mark.parametrize("overrides", [{}, VARIED], ids=["nominal", "driver-variation"])
def test_a_draw_of_many_seeds_holds_each_seeds_scenario_and_true_objectives(scenario, overrides):
    """``factory.draw(seeds)`` (what a batched reset reads, on the streams' raw states) holds every seed's arrays:
    ``draw(seeds)[i]`` is ``make_scenario(config, seeds[i])`` field for field, its arrays are the scenario's, and
    :meth:`~gtpslam_env.scenario.ScenarioFactory.true_objectives` is each scenario's true game's objective fields."""
    config = validate_config({"scenario": scenario, **overrides})
    factory = ScenarioFactory(config)
    seeds = [*SEEDS, 2**32 - 1, 2**32, *range(900, 930)]  # NumPy's seeding path beyond 32 bits too
    batch = factory.draw(seeds)
    assert len(batch) == len(seeds) and batch.seeds == tuple(seeds)
    objectives = factory.true_objectives(batch)
    for i, seed in enumerate(seeds):
        reference = make_scenario(config, seed)
        assert_same(batch[i], reference, f"{scenario} seed {seed}")
        np.testing.assert_array_equal(batch.initial_states[i], reference.initial_states)
        np.testing.assert_array_equal(batch.landmarks[i], reference.landmarks)
        for name, value in objectives.items():
            assert_same(value[i], getattr(reference.true_game, name), f"{scenario} seed {seed} {name}")
    with pytest.raises(IndexError, match="out of range"):
        batch[len(seeds)]
    assert_same(batch[-1], make_scenario(config, seeds[-1]))


def test_a_draw_builds_fresh_scenarios_and_takes_any_seeds():
    """Two scenarios of one draw index share no array with each other or with the draw; few seeds, unseeded ones
    and none at all take NumPy's generators."""
    config = validate_config()
    factory = ScenarioFactory(config)
    batch = factory.draw(list(range(10)))
    a, b = batch[3], batch[3]
    a.landmarks[...] = -1
    a.initial_states[...] = -1
    assert_same(b, make_scenario(config, 3))
    assert_same(batch[3], make_scenario(config, 3))
    assert len(factory.draw([])) == 0
    few = factory.draw([5, None])
    assert_same(few[0], make_scenario(config, 5))
    assert few.seeds[1] is None and few.landmarks.shape == (2, config["landmarks_count"], 2)
