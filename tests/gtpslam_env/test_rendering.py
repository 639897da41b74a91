"""Rendering headless (SDL dummy driver): frames, landmarks drawn, human mode, RecordVideo."""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.wrappers import RecordVideo

import gtpslam_env
from agents import LaneKeepingAgent
from tests.helpers import check_measured

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


def frame_after(config: dict, steps: int = 5, seed: int = 0) -> np.ndarray:
    env = gtpslam_env.parallel_env(config=config, render_mode="rgb_array")
    env.reset(seed=seed)
    for _ in range(steps):
        env.step({a: np.zeros(1, dtype=np.float32) for a in env.agents})
    frame = env.render()
    env.close()
    return frame


@pytest.mark.slow
def test_rgb_array_has_the_configured_size():
    frame = frame_after({"screen_width": 640, "screen_height": 160})
    assert frame.shape == (160, 640, 3) and frame.dtype == np.uint8
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 3  # road, lane lines, vehicles


@pytest.mark.slow
def test_vehicles_and_landmarks_are_drawn():
    with_landmarks = frame_after({})
    without = frame_after({"landmarks_count": 0})
    assert with_landmarks.shape == without.shape
    differ = np.any(with_landmarks != without, axis=2)
    assert differ.sum() > 20
    # the differing pixels carry highway-env's landmark colours (blue; green when measured)
    colours = {tuple(c) for c in with_landmarks[differ]}
    assert colours & {(100, 200, 255), (50, 200, 0)}
    ego_green = np.all(without == (50, 200, 0), axis=2).sum()
    assert ego_green > 20  # the ego is drawn in highway-env's ego colour


@pytest.mark.slow
def test_single_env_rgb_array_and_human_mode():
    env = gym.make("gtpslam_env/Highway-v0", render_mode="rgb_array", config={"screen_width": 300})
    env.reset(seed=0)
    assert env.render().shape == (220, 300, 3)
    env.close()
    human = gtpslam_env.parallel_env(render_mode="human")
    human.reset(seed=0)  # human mode renders at reset and at each step
    human.step({a: np.zeros(1, dtype=np.float32) for a in human.agents})
    assert human.render() is None
    human.close()
    human.close()  # closing twice is fine


@pytest.mark.slow
def test_record_video_writes_a_file(tmp_path):
    env = gym.make("gtpslam_env/Highway-v0", render_mode="rgb_array", config={"horizon": 15, "render_fps": 10})
    folder = tmp_path / "videos"
    env = RecordVideo(env, video_folder=str(folder), episode_trigger=lambda _: True, name_prefix="clip")
    observation, _ = env.reset(seed=0)
    ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    done = False
    while not done:
        observation, _, terminated, truncated, _ = env.step(ego(observation))
        done = terminated or truncated
    env.close()
    videos = list(folder.glob("clip-episode-0.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def colour_count(frame: np.ndarray, colour: tuple[int, int, int]) -> int:
    return int(np.all(frame == colour, axis=2).sum())


@pytest.mark.regression
@pytest.mark.slow
def test_the_observers_returns_are_drawn_as_rays():
    from gtpslam_env.highway.scene import LANDMARK_RAY_COLOR, VEHICLE_RAY_COLOR

    frame = frame_after({})
    # seed 0, step 5: hundreds of teal (landmark) and orange (vehicle) ray pixels
    pixels = [colour_count(frame, LANDMARK_RAY_COLOR), colour_count(frame, VEHICLE_RAY_COLOR)]
    assert pixels[0] > 300 and pixels[1] > 100
    check_measured("rendering.seed0_step5.ray_pixels", pixels, margin=1.2, kind="within")
    blind = frame_after({"sensing_range": 1.0, "vehicle_sensing_range": 1.0})
    assert colour_count(blind, LANDMARK_RAY_COLOR) == 0 and colour_count(blind, VEHICLE_RAY_COLOR) == 0


@pytest.mark.slow
def test_headless_rendering_prints_nothing():
    import subprocess
    import sys

    code = (
        "import numpy as np, gtpslam_env; env = gtpslam_env.parallel_env(render_mode='rgb_array'); "
        "env.reset(seed=0); print(env.render().shape)"
    )
    environment = {k: v for k, v in os.environ.items() if k not in ("XDG_RUNTIME_DIR", "SDL_VIDEODRIVER", "DISPLAY")}
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=environment, check=False)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "(220, 900, 3)"
    assert "XDG_RUNTIME_DIR" not in result.stderr and "error" not in result.stderr.lower(), result.stderr


def test_the_highway_env_objects_are_made_only_when_an_episode_is_drawn(monkeypatch):
    from gtpslam_env.highway.scene import HighwayScene

    builds = []
    real = HighwayScene.build
    monkeypatch.setattr(HighwayScene, "build", lambda self, sim: (builds.append(sim.k), real(self, sim)))
    env = gym.make("gtpslam_env/Highway-v0", render_mode="rgb_array")
    observation, _ = env.reset(seed=0)
    ego = LaneKeepingAgent(env.unwrapped.scenario, 0)
    for _ in range(3):
        observation, *_ = env.step(ego(observation))
    assert builds == []  # stepping without drawing makes no highway-env objects
    first = env.render()
    env.render()
    assert builds == [3]  # made once, at the first frame of the episode
    scene = env.unwrapped.scene
    np.testing.assert_allclose([v.position for v in scene.controlled_vehicles], env.unwrapped.states[:, :2])
    env.reset(seed=0)
    assert builds == [3] and len(scene.road.objects) == 20  # reading the road makes the new episode's
    assert builds == [3, 0]
    assert first.shape[2] == 3
    env.close()
