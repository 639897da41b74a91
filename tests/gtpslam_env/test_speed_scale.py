"""``gtpslam speed scale``: one row per N with every timing, ratios to the first N."""

from __future__ import annotations

import pytest

from gtpslam_env.speed import scale


def test_scale_measures_every_column_and_prints_ratios():
    rows = scale.measure(vehicles=(2, 3), seeds=1, specs=("bundle-adjustment",))
    assert [r["vehicles"] for r in rows] == [2, 3]
    for r in rows:
        assert all(r[k] > 0 for k in ("nash", "bundle-adjustment", "bundle-adjustment CPU", "env_step"))
    table = scale.format_table(rows, ["bundle-adjustment"]).splitlines()
    assert "env_step [ms]" in table[0] and "bundle-adjustment CPU [s]" in table[0] and len(table) == 4
    assert table[2].split()[3] == "1.00"  # the first N's ratio to itself (after N, seeds, the nash time)
    assert all(r["bundle-adjustment its"] >= 1 for r in rows)
    breakdown = scale.format_breakdown(rows, ["bundle-adjustment"]).splitlines()
    assert "its" in breakdown[0] and len(breakdown) == 3 and breakdown[1].split()[-1] == "1.00x"


def test_scale_takes_a_list_of_seeds():
    rows = scale.measure(vehicles=(2,), seeds=[1], specs=("bundle-adjustment",))
    assert rows[0]["seeds"] == 1 and rows[0]["bundle-adjustment"] > 0


@pytest.mark.slow
def test_a_seed_whose_drivers_cannot_play_is_left_out_and_named(monkeypatch):
    import agents

    play = agents.play_episode

    def failing_seed_1(*args, seed, **kwargs):
        if seed == 1:
            raise agents.FeedbackNashError(seed, 0, "the open-loop equilibrium (ibr) did not converge")
        return play(*args, seed=seed, **kwargs)

    monkeypatch.setattr(agents, "play_episode", failing_seed_1)
    skipped: list = []
    rows = scale.measure(vehicles=(2,), seeds=2, specs=("bundle-adjustment",), skipped=skipped)
    assert rows[0]["seeds"] == 1 and rows[0]["bundle-adjustment"] > 0
    assert [s[:2] for s in skipped] == [(2, 1)] and "seed 1, step 0" in skipped[0][2]
    assert scale.format_table(rows, ["bundle-adjustment"]).splitlines()[2].split()[1] == "1"


def test_no_seed_that_can_play_is_an_error(monkeypatch):
    import agents

    def never(*args, seed, **kwargs):
        raise agents.FeedbackNashError(seed, 0, "did not converge")

    monkeypatch.setattr(agents, "play_episode", never)
    with pytest.raises(RuntimeError, match="no seed of 0..0 could play"):
        scale.measure(vehicles=(2,), seeds=1, specs=("bundle-adjustment",))
