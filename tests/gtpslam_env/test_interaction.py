"""The interaction measure (``python -m gtpslam_env scenario``): its figures on hand-made
trajectories, and one short run of the command."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env import interaction
from gtpslam_env.cli import main


def test_departure_is_each_vehicles_largest_distance():
    a = np.zeros((2, 4, 3))
    b = a.copy()
    b[0, 2, :2] = [3.0, 4.0]
    b[1, 1, 1] = -1.5
    np.testing.assert_allclose(interaction.departures(a, b), [5.0, 1.5])


def test_smallest_gap_counts_only_steps_both_drove():
    s = np.zeros((3, 5, 3))
    s[0, :, 0] = np.arange(5) * 10.0
    s[1, :, 0] = np.arange(5) * 10.0 + 8.0
    s[2, :, 0] = [100.0, 50.0, 45.0, 35.0, 30.0]  # meets vehicle 1 at step 3 (3 m apart)
    assert interaction.smallest_gap(s) == pytest.approx(3.0)
    assert interaction.smallest_gap(s, np.array([-1, 2, -1])) == pytest.approx(5.0)  # vehicles 0 and 2, step 3


def test_lane_changes_count_arrivals_at_another_lane():
    centers = np.array([0.0, 4.0, 8.0])
    s = np.zeros((2, 6, 3))
    s[0, :, 1] = [0.0, 1.5, 3.5, 4.2, 6.0, 8.1]  # 0 → 1 → 2
    s[1, :, 1] = [4.0, 3.0, 2.5, 3.8, 4.0, 4.0]  # wanders, never arrives elsewhere
    assert interaction.count_lane_changes(s, centers) == 2


def test_events_flag_a_collision_and_leaving_the_road():
    from types import SimpleNamespace

    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario

    sc = make_scenario(validate_config(), 0)
    s = np.zeros((2, 3, 3))
    s[0, :, 0] = [0.0, 10.0, 20.0]
    s[1, :, 0] = [30.0, 20.0, 21.0]  # overlaps vehicle 0 at step 2
    s[1, 2, 1] = 1.0
    log = SimpleNamespace(states=s, finish_steps=np.array([-1, -1]))
    assert interaction._events(log, sc) == (True, False)
    s[1, 2, 1] = 20.0  # far off the road, no contact
    assert interaction._events(log, sc) == (False, True)


def test_the_scenario_command_prints_a_row(capsys):
    assert main(["scenario", "highway", "--seeds", "1", "--collision-seeds", "2", "--config", '{"horizon": 20}']) == 0
    out = capsys.readouterr().out.splitlines()
    assert "dep med" in out[0]
    row = out[2].split()
    assert row[:5] == ["highway", "4", "1", "2", "open-loop"]  # scenario, N, seeds solved, played, drivers
    assert int(row[-3]) == 0  # no collision in the first 20 steps of the default world
    assert out[-1] == "highway: no collision in 2 played seeds"


def test_the_scenario_command_plays_a_list_of_seeds_without_solving(capsys):
    cmd = ["scenario", "highway", "--seeds", "0", "--collision-seeds", "3,0-1", "--config", '{"horizon": 10}']
    assert main(cmd) == 0
    out = capsys.readouterr().out.splitlines()
    row = out[2].split()
    assert row[:5] == ["highway", "4", "0", "3", "open-loop"]  # none solved, seeds 0, 1, 3 played
    assert row[6:9] == ["-", "-", "-"] and row[-1] == "-"  # no equilibrium figures without a solve
    assert out[-1] == "highway: no collision in 3 played seeds"


def test_collision_seeds_are_a_count_or_seeds_and_ranges():
    import argparse

    from gtpslam_env.cli.scenario import seed_list

    assert seed_list("100") == 100
    assert seed_list("57,12,40-42,12") == [12, 40, 41, 42, 57]
    for bad in ("3-1", "a", "1,,2", "-4"):
        with pytest.raises(argparse.ArgumentTypeError, match="expected a count M"):
            seed_list(bad)


def test_the_colliding_seeds_are_named_with_their_pairs_and_first_contact():
    from types import SimpleNamespace

    s = np.zeros((3, 4, 3))
    s[:, :, 0] = [[0.0, 10.0, 20.0, 30.0], [50.0, 40.0, 21.0, 40.0], [100.0, 100.0, 100.0, 100.0]]
    log = SimpleNamespace(states=s, finish_steps=np.array([-1, -1, -1]))
    assert interaction.first_contact_step(log) == 2
    assert interaction.first_contact_step(SimpleNamespace(states=s, finish_steps=np.array([1, -1, -1]))) is None
    row = dict(gap=1.0, lane_changes=0, off_road=False)
    seeds = (
        interaction.SeedInteraction(seed=4, collided=False, **row),
        interaction.SeedInteraction(seed=9, collided=True, collision_pairs=((0, 1), (2, 5)), collision_step=2, **row),
    )
    result = interaction.ScenarioInteraction("dense", "feedback", seeds, n_vehicles=3)
    assert result.colliding_seeds == (9,)
    assert result.summary()["colliding_seeds"] == [9]
    assert interaction.format_collisions(result) == "dense: collided in seeds 9 (0-1, 2-5 at step 2)"


def test_the_scenario_command_rejects_an_unknown_name(capsys):
    assert main(["scenario", "roundabout"]) == 2
    assert "roundabout" in capsys.readouterr().err


def test_dense_puts_a_fast_driver_behind_a_slow_one_in_every_lane():
    from gtpslam_env.config import validate_config, vehicle_speeds

    config = validate_config({"scenario": "dense"})
    lanes, x, v = np.asarray(config["start_lanes"]), np.asarray(config["start_offsets"]), vehicle_speeds(config)
    for lane in range(config["lanes_count"]):
        order = np.argsort(x[lanes == lane])
        speeds, gaps = v[lanes == lane][order], np.diff(x[lanes == lane][order])
        np.testing.assert_array_equal(gaps, 20.0)  # three car lengths of gap
        np.testing.assert_array_equal(np.diff(speeds), [-3.0, 3.0, -3.0])  # back to front: fast, slow, ...


@pytest.mark.slow
def test_dense_drivers_depart_from_their_plans_without_touching():
    """The nominal equilibrium of dense (one 16-driver solve): it converges, moves the median driver
    more than 2 m from its non-interacting plan (measured 2.22 m; max 5.80 m) and keeps every pair
    apart (measured 3.56 m centre to centre, side by side) and every car on the road."""
    from agents.nash import solve_equilibrium
    from gtpslam_env.config import validate_config
    from gtpslam_env.scenario import make_scenario

    sc = make_scenario(validate_config({"scenario": "dense", "initial_state_std": [0.0, 0.0, 0.0]}), 0)
    eq = solve_equilibrium(sc.true_game)
    free = solve_equilibrium(sc.true_game.without_interactions())
    assert eq.converged
    d = interaction.departures(eq.states, free.states)
    assert np.median(d) > 2.0
    assert interaction.smallest_gap(eq.states) > 3.0
    assert not sc.road.off_road(eq.states).any()


@pytest.mark.slow
def test_dense_seeds_41_and_95_do_not_collide():
    """Without the contact barrier these two seeds of 0-99 collided (the weave of vehicles 7 and 10,
    docs/environments/scenarios.md#why-dense-seeds-41-and-95-collided); with it they get by, on the road."""
    result = interaction.measure("dense", 0, played=[41, 95])
    assert [(s.seed, s.collision_pairs) for s in result.seeds if s.collided] == []
    assert not any(s.off_road for s in result.seeds)


@pytest.mark.slow
def test_without_the_contact_barrier_dense_seed_95_collides():
    """The same seed with the contact barrier off (``contact=None``): the bounded hinge alone lets 7 and 10 touch."""
    result = interaction.measure("dense", 0, config={"contact": None}, played=[95])
    assert [(s.seed, s.collision_pairs) for s in result.seeds if s.collided] == [(95, ((7, 10),))]
