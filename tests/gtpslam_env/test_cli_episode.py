"""``gtpslam episode``: a seeded episode, its summary, and the files it writes."""

from __future__ import annotations

import pytest

from gtpslam_env import EpisodeLog, cli


@pytest.mark.slow
def test_episode_summary_log_and_frame(tmp_path, capsys):
    log_path, png = tmp_path / "out" / "log.npz", tmp_path / "frame.png"
    code = cli.main(["episode", "--seed", "2", "--save", str(log_path), "--render", str(png)])
    out = capsys.readouterr().out
    assert code == 0
    assert "166 steps" in out and "closest approach" in out and "landmark returns" in out
    for agent in ("vehicle_0", "vehicle_1", "vehicle_2", "vehicle_3"):
        line = next(line for line in out.splitlines() if line.startswith(agent))
        assert "1/1" in line and "truncated at step 166" in line  # each did its one lane change
    log = EpisodeLog.load(log_path)
    assert log.seed == 2 and log.states.shape == (4, 167, 3)
    assert f"landmark returns: {len(log.landmark_returns)}" in out
    import matplotlib.image

    assert matplotlib.image.imread(png).shape[:2] == (220, 900)


@pytest.mark.slow
def test_episode_config_json_and_file(tmp_path, capsys):
    path = tmp_path / "config.json"
    path.write_text('{"horizon": 12, "opponent": "random"}')
    assert cli.main(["episode", "--config", str(path)]) == 0
    assert "12 steps" in capsys.readouterr().out
    assert cli.main(["episode", "--config", '{"horizon": 7}']) == 0
    assert "7 steps" in capsys.readouterr().out


def test_episode_bad_config_is_a_clear_error(capsys):
    assert cli.main(["episode", "--config", '{"noise": 1}']) == 2
    assert "unknown config key 'noise'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["episode", "--config", "{not json"])
    assert "neither a JSON file nor a JSON object" in capsys.readouterr().err


@pytest.mark.slow
def test_episode_video(tmp_path, capsys):
    folder = tmp_path / "videos"
    assert cli.main(["episode", "--config", '{"horizon": 10}', "--video", str(folder)]) == 0
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1 and videos[0].stat().st_size > 0
    assert str(videos[0]) in capsys.readouterr().out


def test_commands_are_registered():
    assert "episode" in cli.COMMANDS
    parser = cli.build_parser()
    assert parser.parse_args(["episode", "--seed", "4"]).seed == 4
