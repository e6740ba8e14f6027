"""Tests of torchrl_pref.transforms.frames (PrepareFrames)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite

from torchrl_pref.transforms.frames import PrepareFrames


def rendered(n=3, h=40, w=60, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, h, w, 3), generator=gen, dtype=torch.uint8)


def test_resize_matches_opencv_area():
    frames = rendered()
    out = PrepareFrames(size=24)(TensorDict(pixels=frames, batch_size=[3]))["pixels"]
    assert out.shape == (3, 3, 24, 24) and out.dtype == torch.uint8
    ref = cv2.resize(frames[1].numpy(), (24, 24), interpolation=cv2.INTER_AREA)
    assert np.array_equal(out[1].permute(1, 2, 0).numpy(), ref)


def test_grayscale_and_flip():
    frames = rendered(1, 24, 24)
    gray = PrepareFrames(size=24, grayscale=True)._apply_transform(frames)
    assert gray.shape == (1, 1, 24, 24)
    ref = cv2.cvtColor(frames[0].numpy(), cv2.COLOR_RGB2GRAY)
    assert np.array_equal(gray[0, 0].numpy(), ref)
    flipped = PrepareFrames(size=24, flip=True)._apply_transform(frames)
    assert torch.equal(flipped[0], frames[0].flip(0, 1).permute(2, 0, 1))


def test_spec():
    spec = Composite(pixels=Bounded(0, 255, (400, 600, 3), dtype=torch.uint8))
    out = PrepareFrames(size=84, grayscale=True).transform_observation_spec(spec)
    assert out["pixels"].shape == (1, 84, 84) and out["pixels"].dtype == torch.uint8


def test_bad_input():
    with pytest.raises(ValueError, match=r"\[\*B, H, W, 3\]"):
        PrepareFrames()._apply_transform(torch.zeros(2, 3, 40, 40, dtype=torch.uint8))
    with pytest.raises(ValueError, match="size"):
        PrepareFrames(size=0)
