"""Shared fixtures of the solver tests: the default scenario and its equilibria."""

from __future__ import annotations

import numpy as np
import pytest

from gtpslam_env.config import validate_config
from gtpslam_env.scenario import make_scenario
from gtpslam_env.solver import solve_ibr, solve_potential
from tests.helpers import make_measurements


@pytest.fixture(scope="session")
def scenario():
    return make_scenario(validate_config(), seed=0)


@pytest.fixture(scope="session")
def ibr_solution(scenario):
    return solve_ibr(scenario.true_game)


@pytest.fixture(scope="session")
def potential_solution(scenario):
    return solve_potential(scenario.true_game)


@pytest.fixture(scope="session")
def estimation(scenario, ibr_solution):
    """The estimation game of the default scenario, measurements from the equilibrium trajectory."""
    rng = np.random.default_rng(1)
    truth = ibr_solution.states
    measurements = make_measurements(truth, scenario.landmarks, rng)
    guess = scenario.landmarks + rng.normal(size=scenario.landmarks.shape) * 2.0
    return {
        "game": scenario.nominal_game,
        "measurements": measurements,
        "states": truth,
        "landmarks": scenario.landmarks,
        "landmarks_guess": guess,
    }
