"""Feedback Nash strategies of the traffic game: the cache tells games with other traffic terms apart."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from agents.feedback import _game_key
from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario


def test_the_strategy_cache_key_covers_speeds_and_the_traffic_terms():
    sc = make_scenario(validate_config({"scenario": "merge"}), 0)
    g, nominal = sc.true_game, sc.nominal_initial_states

    def key(game):
        return _game_key(game, nominal, 0.5, "ibr", {})

    base = key(g)
    assert key(replace(g)) == base
    assert key(replace(g, proximity_length=12.0)) != base
    assert key(replace(g, road_low=g.road_low - 0.5)) != base
    assert key(replace(g, road_low=None, road_high=None)) != base
    assert key(replace(g, speed=g.speed + np.arange(g.n_players) * 0.1)) != base
