"""Tests of torchrl_pref.envs.mountaincar_render: MountainCar's scene drawn at the frame size."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.envs.mountaincar_render import DrawnMountainCar, draw_mountaincar
from torchrl_pref.transforms.frames import PrepareFrames


@pytest.fixture(scope="module")
def pygame_env():
    env = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
    env.reset(seed=0)
    yield env
    env.close()


def pygame_frame(env, position: float, size: int) -> np.ndarray:
    env.unwrapped.state = np.array([position, 0.0])
    return PrepareFrames(size=size, grayscale=True)._prepare(env.render())[..., 0]


def car_centre(frame: np.ndarray) -> np.ndarray:
    """Mean (x, y) of the dark pixels: the car body (the track and pole are light grey)."""
    ys, xs = np.nonzero(frame < 60)
    return np.array([xs.mean(), ys.mean()])


@pytest.mark.parametrize("size", [48, 84])
@pytest.mark.parametrize("position", np.linspace(-1.15, 0.55, 7).round(3).tolist())
def test_drawn_frames_match_gymnasium_s_render_resized(pygame_env, size, position):
    reference = pygame_frame(pygame_env, position, size).astype(np.float64)
    drawn = PrepareFrames(size=size, grayscale=True)._prepare(draw_mountaincar(position, size))
    drawn = drawn[..., 0].astype(np.float64)
    assert np.abs(reference - drawn).mean() < 1.5  # grey levels, 0..255
    assert np.abs(car_centre(reference) - car_centre(drawn)).max() < 1.0  # pixels
    # the thin track keeps its ink: the same darkness in total, within 15%
    assert abs((255 - drawn).sum() / (255 - reference).sum() - 1) < 0.15


def test_the_car_moves_with_the_position():
    left, right = (car_centre(draw_mountaincar(p, 48)[..., 0]) for p in (-0.9, 0.3))
    assert right[0] - left[0] > 15


def test_make_env_draws_the_state_s_position_and_pygame_stays_one_flag_away():
    env = make_env("mountaincar", seed=0, size=48, grayscale=True)
    rollout = env.rollout(20)
    for step in (0, 10, 19):
        position = rollout["next", "observation"][step, 0].item()
        expected = PrepareFrames(size=48, grayscale=True)._prepare(draw_mountaincar(position, 48))
        assert torch.equal(rollout["next", "pixels"][step, 0], torch.from_numpy(expected[..., 0]))
    env.close()
    slow = make_env("mountaincar", seed=0, size=48, grayscale=True, fast_render=False)
    frames = slow.rollout(3)["next", "pixels"]
    assert frames.shape == (3, 1, 48, 48) and frames.float().std() > 5
    slow.close()


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="size and supersample"):
        draw_mountaincar(0.0, size=0)
    with pytest.raises(ValueError, match="render_mode=None"):
        DrawnMountainCar(gym.make("MountainCarContinuous-v0"), 48)
