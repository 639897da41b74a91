"""metrics.rpe on hand-computed cases (which pairs are scored, the frame of the error), and
against evo's RPE on the files gtpslam_env.export writes (that pins the convention)."""

import math

import numpy as np
import pytest

from gtpslam_env.metrics import driven_mask, rpe, scored_mask
from tests.gtpslam_env.test_metrics import estimate, tiny_log


def straight_log(finish_steps=(3, 3)):
    """tiny_log: two vehicles driving straight (constant heading) for K = 3 steps of length ``step``."""
    log = tiny_log(finish_steps=finish_steps)
    np.testing.assert_allclose(log.states[..., 2], np.broadcast_to(log.states[:, :1, 2], (2, 4)), atol=1e-15)
    return log, log.true_game.speed * log.dt


def test_a_constant_offset_of_the_whole_trajectory_has_no_relative_error():
    log, _ = straight_log()
    s = log.states.copy()
    s[0, :, :2] += [5.0, -2.0]
    s[1, :, :2] += [-30.0, 1.5]
    m = rpe(estimate(s, None), log)
    assert m["position"] == pytest.approx(0.0, abs=1e-12) and m["heading"] == pytest.approx(0.0, abs=1e-12)
    assert m["pairs"] == 6 and m["vehicle_pairs"] == [3, 3] and m["delta"] == 1


def test_x0_starts_a_pair():
    """The motion out of x_0 is scored (module doc): a 1 m error of x_0 alone is one pair's 1 m."""
    log, _ = straight_log()
    s = log.states.copy()
    s[0, 0, 0] += 1.0
    m = rpe(estimate(s, None), log)
    assert m["vehicle_position"] == pytest.approx([math.sqrt(1.0 / 3), 0.0])
    assert m["ego_position"] == pytest.approx(math.sqrt(1.0 / 3))
    assert m["position"] == pytest.approx(math.sqrt(1.0 / 6))


def test_a_heading_error_at_one_step():
    """θ̂_2 = θ_2 + 0.2 (entered as 0.2 − 2π: wrapped): pairs (1,2) and (2,3) are 0.2 rad off;
    pair (2,3)'s motion, seen from the rotated pose 2, is rotated by −0.2: 2·step·sin(0.1) off."""
    log, step = straight_log()
    s = log.states.copy()
    s[0, 2, 2] += 0.2 - 2 * math.pi
    m = rpe(estimate(s, None), log)
    assert m["vehicle_heading"] == pytest.approx([math.sqrt(2 * 0.04 / 3), 0.0])
    assert m["ego_heading"] == pytest.approx(math.sqrt(2 * 0.04 / 3))
    assert m["heading"] == pytest.approx(math.sqrt(2 * 0.04 / 6))
    assert m["vehicle_position"] == pytest.approx([math.sqrt((2 * step * math.sin(0.1)) ** 2 / 3), 0.0])


def test_a_constant_heading_error_rotates_every_motion():
    """θ̂_k = θ_k + 0.1 at every k: no relative heading error, each motion 2·step·sin(0.05) off."""
    log, step = straight_log()
    s = log.states.copy()
    s[:, :, 2] += 0.1
    m = rpe(estimate(s, None), log)
    assert m["heading"] == pytest.approx(0.0, abs=1e-12)
    assert m["position"] == pytest.approx(2 * step * math.sin(0.05))


def test_each_vehicle_is_scored_only_up_to_its_finish_step():
    log, step = straight_log(finish_steps=(3, 1))
    s = log.states.copy()
    s[1, 2:, :2] += 50.0  # vehicle 1 finished at k = 1: its coasting is not scored
    s[1, 1, 1] += 0.3  # ... but its motion from x_0 to x_1 is
    m = rpe(estimate(s, None), log)
    assert m["vehicle_pairs"] == [3, 1] and m["pairs"] == 4
    assert m["vehicle_position"] == pytest.approx([0.0, 0.3])
    two = rpe(estimate(s, None), log, delta=2)
    assert two["vehicle_pairs"] == [2, 0] and two["delta"] == 2
    assert math.isnan(two["vehicle_position"][1]) and math.isnan(two["vehicle_heading"][1])
    assert two["position"] == pytest.approx(0.0)
    # pairs end at a scored step and start at a driven one
    np.testing.assert_array_equal(driven_mask(log), [[True] * 4, [True, True, False, False]])
    np.testing.assert_array_equal(driven_mask(log) & (np.arange(4) >= 1), scored_mask(log))


def test_delta_beyond_the_episode_gives_no_pair():
    log, _ = straight_log()
    m = rpe(estimate(log.states, None), log, delta=4)
    assert m["pairs"] == 0 and math.isnan(m["position"]) and math.isnan(m["heading"])


@pytest.mark.parametrize("delta", [0, -1, 1.5, True, "1"])
def test_bad_delta_is_named(delta):
    log, _ = straight_log()
    with pytest.raises(ValueError, match=rf"delta = {delta!r} is invalid: expected a whole number of steps >= 1"):
        rpe(estimate(log.states, None), log, delta=delta)


def test_bad_estimates_are_named():
    log, _ = straight_log()
    with pytest.raises(ValueError, match="estimate.states has shape"):
        rpe(estimate(log.states[:, :2], None), log)
    bad = log.states.copy()
    bad[0, 1, 2] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        rpe(estimate(bad, None), log)


# --- against evo ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A real episode (vehicle 2 cut short at step 25), gtp-slam's estimate and its exported TUM files."""
    import estimators
    from gtpslam_env.export import export_tum
    from tests.gtpslam_env.test_export import episode

    tmp = tmp_path_factory.mktemp("rpe")
    log, _ = episode(tmp)
    est = estimators.make("gtp-slam").estimate(log.problem())
    return log, est, export_tum(est, log, tmp / "tum")


@pytest.mark.parametrize(("delta", "all_pairs"), [(1, False), (1, True), (3, True), (7, True)])
def test_rpe_is_evos_on_the_exported_files(exported, delta, all_pairs):
    """evo's RPE (delta in frames, no alignment) on each vehicle's files is rpe's per vehicle:
    translation part to 1e-6 m, rotation angle to 1e-9 rad. evo's default (consecutive pairs
    0→δ, δ→2δ, …) is rpe's only at δ = 1; rpe scores every pair (evo's all_pairs)."""
    pytest.importorskip("evo")
    from evo.core import metrics, sync
    from evo.tools import file_interface

    log, est, written = exported
    m = rpe(est, log, delta=delta)
    for i, (truth, estimate_file) in enumerate(zip(written.truth, written.estimate, strict=True)):
        ref, traj = sync.associate_trajectories(
            file_interface.read_tum_trajectory_file(str(truth)),
            file_interface.read_tum_trajectory_file(str(estimate_file)),
        )
        errors = {}
        for relation in (metrics.PoseRelation.translation_part, metrics.PoseRelation.rotation_angle_rad):
            evo_rpe = metrics.RPE(relation, delta=delta, delta_unit=metrics.Unit.frames, all_pairs=all_pairs)
            evo_rpe.process_data((ref, traj))
            errors[relation] = np.asarray(evo_rpe.error)
        translation = errors[metrics.PoseRelation.translation_part]
        assert translation.size == m["vehicle_pairs"][i]
        assert math.sqrt(np.mean(translation**2)) == pytest.approx(m["vehicle_position"][i], abs=1e-6)
        rotation = errors[metrics.PoseRelation.rotation_angle_rad]
        assert math.sqrt(np.mean(rotation**2)) == pytest.approx(m["vehicle_heading"][i], abs=1e-9)
    assert m["position"] > 1e-3 and m["heading"] > 1e-5  # a real estimate: not a comparison of zeros
