"""No estimator reads the ground truth: every built-in gives the same estimate from a log whose
truth-bearing fields are poisoned, for the configured observer and for another one."""

import dataclasses

import numpy as np
import pytest

import agents
import estimators
from estimators.registry import BUILTINS
from gtpslam_env.game import OBJECTIVE_FIELDS
from gtpslam_env.log import EpisodeLog

ROAD_BARRIER_FIELDS = ("road_barrier_width", "road_barrier_inset", "sigma_road_barrier", "road_barrier_relax")


@pytest.fixture(scope="module")
def episode():
    # odometry on, so that its returns (and the other vehicles' odometry) are covered too
    return agents.play_episode(config={"noise_std": 0.2, "ego_odometry_std": 0.5}, seed=3)


def poisoned(log: EpisodeLog, observer: int) -> EpisodeLog:
    """``log`` with NaN in everything ``log.problem(observer)`` must not reveal: the states (but
    the observer's own start and objective, which it knows), the controls, the landmarks (and two more that
    nobody measured, of a kind no one uses), the true game, and the other vehicles' returns."""
    nan = float("nan")
    states = np.full_like(log.states, nan)
    states[observer, 0] = log.states[observer, 0]
    true_game = dataclasses.replace(
        log.true_game,
        **{
            f.name: np.full_like(np.asarray(getattr(log.true_game, f.name), dtype=float), nan)
            for f in dataclasses.fields(log.true_game)
            # the speed is validated positive: poisoned with an absurd one instead; the longitudinal model is a name;
            # the road barrier's constants are the told game's too (off at width 0, and it needs a road term, which
            # this world has not): left as they are
            if f.name not in ("interactions", "speed", "longitudinal", *ROAD_BARRIER_FIELDS)
            and getattr(log.true_game, f.name) is not None
        },
    )
    true_game = dataclasses.replace(true_game, speed=1e9, dt=nan, sigma_interaction=nan)
    own = {}  # but the observer's own objective, which it knows (it drives its plan)
    for name in OBJECTIVE_FIELDS:
        value = np.array(getattr(true_game, name))
        value[observer] = np.asarray(getattr(log.true_game, name))[observer]
        own[name] = value
    true_game = dataclasses.replace(true_game, **own)

    def others(rec):
        values = np.array(rec.values, dtype=float)
        values[rec.observer != observer] = nan
        return dataclasses.replace(rec, values=values)

    return dataclasses.replace(
        log,
        states=states,
        controls=np.full_like(log.controls, nan),
        landmarks=np.full((log.landmarks.shape[0] + 2, 2), nan),
        landmark_kinds=np.append(log.landmark_kinds, ["poison", "poison"]),
        true_game=true_game,
        landmark_returns=others(log.landmark_returns),
        relative_returns=others(log.relative_returns),
        odometry=others(log.odometry),
    )


@pytest.mark.parametrize("observer", [0, 2])
# every batch estimator but the oracle (reads_truth: oracle-objectives, tests/estimators/test_oracle_objectives.py);
# the online ones are given the same problem, step by step (estimators.run)
@pytest.mark.parametrize(
    "name",
    [n for n, e in BUILTINS.items() if e.kind == "batch" and not getattr(estimators.factory(n), "reads_truth", False)],
)
@pytest.mark.slow
def test_estimators_never_read_the_ground_truth(episode, name, observer):
    assert len(episode.odometry) and len(episode.problem(observer).measurements.odometry)
    clean = estimators.make(name).estimate(episode.problem(observer))
    bad = poisoned(episode, observer).problem(observer)
    assert bad.n_landmarks == clean.landmarks.shape[0]
    again = estimators.make(name).estimate(bad)
    for field in ("states", "controls", "landmarks"):
        np.testing.assert_array_equal(getattr(again, field), getattr(clean, field))
