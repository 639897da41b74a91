"""The recorder (gtpslam_env.recorder): the episode's odometry drawn as the episode runs, read per
step by the online hook without building the log."""

from __future__ import annotations

import dataclasses

import numpy as np

import gtpslam_env
from gtpslam_env.recorder import draw_odometry
from gtpslam_env.simulation import Simulation
from tests.helpers import lane_keeping_drivers, register_dead_reckoning_online

NAME = register_dead_reckoning_online()

CONFIG = {"ego_odometry_std": 0.05, "horizon": 20, "noise_std": 0.3}


def test_the_logged_odometry_is_drawn_once_and_read_per_step():
    env = gtpslam_env.parallel_env(config=CONFIG)
    obs, _ = env.reset(seed=3)
    drivers = lane_keeping_drivers(env)
    while env.agents:
        obs, *_ = env.step({a: drivers[a](obs[a]) for a in env.agents})
    log, rec = env.episode_log, env.sim.recorder
    expected = draw_odometry(log.config, log.seed, log.controls, log.finish_steps)
    for f in dataclasses.fields(expected):
        np.testing.assert_array_equal(getattr(log.odometry, f.name), getattr(expected, f.name))
    od = log.odometry
    for k in (0, 7, log.steps - 1):
        one = rec.odometry(k, 2)
        row = od.select((od.step == k) & (od.observer == 2))
        np.testing.assert_array_equal(one.values, row.values)
        assert one.std[0] == 0.05 and one.step[0] == k


def test_the_online_hook_does_not_build_the_log_per_step(monkeypatch):
    built = []
    original = Simulation.episode_log.fget
    monkeypatch.setattr(Simulation, "episode_log", property(lambda sim: built.append(sim.k) or original(sim)))
    env = gtpslam_env.parallel_env(config={**CONFIG, "online_estimator": NAME})
    obs, _ = env.reset(seed=3)
    drivers = lane_keeping_drivers(env)
    while env.agents:
        obs, *_ = env.step({a: drivers[a](obs[a]) for a in env.agents})
    assert built == [0]  # once, at reset (the start's knowledge); never per step
