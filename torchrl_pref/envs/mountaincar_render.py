"""MountainCar's scene drawn with OpenCV at the frame size the reward model reads.

gymnasium draws MountainCar with pygame on a 400x600 surface; the package then
shrinks it to ``size x size`` (48 in the demo). Measured on a 2-core Xeon, that
render and the copies of its 720 kB frame take ~4.7 ms of the 5.2 ms a pixel
step costs (a state step: 0.5 ms), 40% of the demo's wall time.
:func:`draw_mountaincar` draws the same scene (gymnasium's coordinates: track,
car body, wheels, flag) directly at ``supersample x size`` and averages it down
to ``size``: the frame a ``PrepareFrames`` resize of gymnasium's render gives, to
within anti-aliasing (``tests/envs/test_mountaincar_render.py`` bounds the difference),
at a fraction of the cost (``benchmarks/render.py``). :class:`DrawnMountainCar`
makes it the env's ``render()``; ``make_env("mountaincar", fast_render=True)`` (the
default) uses it, ``fast_render=False`` keeps gymnasium's pygame frames.
"""

from __future__ import annotations

import math

import cv2
import gymnasium as gym
import numpy as np
import torch

#: gymnasium's MountainCar geometry, in its 600x400 screen pixels (y up).
_SCREEN_W, _SCREEN_H = 600.0, 400.0
_MIN_POSITION, _MAX_POSITION, _GOAL_POSITION = -1.2, 0.6, 0.45
_SCALE = _SCREEN_W / (_MAX_POSITION - _MIN_POSITION)
_CAR_W, _CAR_H, _CLEARANCE = 40.0, 20.0, 10.0
_WHEEL_RADIUS = int(_CAR_H / 2.5)
_LINE_INK = 680.0
_SHIFT = 4  # OpenCV's sub-pixel bits for polygon and circle coordinates
_TRACK_X = np.linspace(_MIN_POSITION, _MAX_POSITION, 100)


def car_height(position):
    """gymnasium's track height at ``position`` (NumPy arrays or torch tensors).

    Examples:
        >>> round(float(car_height(0.0)), 2)
        0.55
    """
    sin = torch.sin if isinstance(position, torch.Tensor) else np.sin
    return sin(3 * position) * 0.45 + 0.55


def _rotate(points: np.ndarray, angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def draw_mountaincar(position: float, size: int = 84, supersample: int = 4) -> np.ndarray:
    """The scene at car ``position`` as a ``[size, size, 3]`` uint8 RGB frame.

    Args:
        position: the car's position (the first entry of MountainCar's state).
        size: frame height and width; gymnasium's 400x600 frame is squeezed to a
            square, as ``PrepareFrames`` squeezes it.
        supersample: the scene is drawn at ``supersample * size`` and averaged down
            (OpenCV's area interpolation, as ``PrepareFrames``).

    Examples:
        >>> frame = draw_mountaincar(-0.5, size=48)
        >>> frame.shape, frame.dtype
        ((48, 48, 3), dtype('uint8'))
        >>> int(frame.min()) < 20, int(frame.max())  # the black car (edges averaged) on white
        (True, 255)
    """
    if size < 1 or supersample < 1:
        raise ValueError(f"size and supersample must be >= 1, got {size} and {supersample}.")
    side = size * supersample
    to_frame = np.array([side / _SCREEN_W, side / _SCREEN_H])

    def pixels(points) -> np.ndarray:
        """gymnasium's screen coordinates (y up) -> fixed-point frame pixels (y down)."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        xy = np.stack([points[:, 0], _SCREEN_H - points[:, 1]], axis=-1) * to_frame
        return np.round(xy * (1 << _SHIFT)).astype(np.int32)

    frame = np.full((side, side, 3), 255, dtype=np.uint8)
    track = np.stack([(_TRACK_X - _MIN_POSITION) * _SCALE, car_height(_TRACK_X) * _SCALE], -1)
    # gymnasium's anti-aliased lines are 1 screen pixel wide, thinner than a pixel here:
    # drawn 1 pixel wide in the grey that leaves the same ink after averaging (measured:
    # pygame's track holds the ink of a line side/680 pixels wide)
    ink = round(255 * (1 - min(1.0, side / _LINE_INK)))
    line = (ink, ink, ink)
    cv2.polylines(frame, [pixels(track)], False, line, 1, cv2.LINE_AA, _SHIFT)

    angle = math.cos(3 * position)
    origin = np.array(
        [(position - _MIN_POSITION) * _SCALE, _CLEARANCE + car_height(position) * _SCALE]
    )
    body = np.array(
        [[-_CAR_W / 2, 0], [-_CAR_W / 2, _CAR_H], [_CAR_W / 2, _CAR_H], [_CAR_W / 2, 0]]
    )
    cv2.fillPoly(frame, [pixels(_rotate(body, angle) + origin)], (0, 0, 0), cv2.LINE_AA, _SHIFT)
    axes = (_WHEEL_RADIUS * to_frame * (1 << _SHIFT)).round().astype(int)
    for wheel in _rotate(np.array([[_CAR_W / 4, 0], [-_CAR_W / 4, 0]]), angle) + origin:
        center = tuple(int(v) for v in pixels(np.floor(wheel))[0])
        cv2.ellipse(frame, center, tuple(axes), 0, 0, 360, (128, 128, 128), -1, cv2.LINE_AA, _SHIFT)

    flag_x = int((_GOAL_POSITION - _MIN_POSITION) * _SCALE)
    flag_y = int(car_height(_GOAL_POSITION) * _SCALE)
    pole = pixels([[flag_x, flag_y], [flag_x, flag_y + 50]])
    cv2.line(frame, tuple(pole[0]), tuple(pole[1]), line, 1, cv2.LINE_AA, _SHIFT)
    pennant = [[flag_x, flag_y + 50], [flag_x, flag_y + 40], [flag_x + 25, flag_y + 45]]
    cv2.fillPoly(frame, [pixels(pennant)], (204, 204, 0), cv2.LINE_AA, _SHIFT)
    if supersample == 1:
        return frame
    return cv2.resize(frame, (size, size), interpolation=cv2.INTER_AREA)


class DrawnMountainCar(gym.Wrapper):
    """A gymnasium MountainCar whose ``render()`` is :func:`draw_mountaincar` at ``size``.

    Args:
        env: a ``MountainCarContinuous-v0`` (or ``MountainCar-v0``) env made with
            ``render_mode="rgb_array"``.
        size: frame height and width.

    Examples:
        >>> raw = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
        >>> env = DrawnMountainCar(raw, size=48)
        >>> _ = env.reset(seed=0)
        >>> env.render().shape
        (48, 48, 3)
    """

    def __init__(self, env: gym.Env, size: int) -> None:
        if env.render_mode != "rgb_array":
            raise ValueError(
                "DrawnMountainCar draws rgb_array frames; the env has "
                f"render_mode={env.render_mode!r}."
            )
        super().__init__(env)
        self.size = size

    def render(self) -> np.ndarray:
        # MountainCarEnv's (position, velocity); gym.Env declares no state
        position = self.unwrapped.state[0]  # type: ignore[attr-defined]
        return draw_mountaincar(float(position), self.size)
