import pytest
import torch
import torch.nn.functional as F

from torchrl_pref import PixelEncoder, random_shift


def test_random_shift_is_a_crop_of_the_replicate_padded_frame():
    frames = torch.randint(0, 255, (16, 3, 12, 12), dtype=torch.uint8)
    shifted = random_shift(frames, pad=2, generator=torch.Generator().manual_seed(0))
    assert shifted.shape == frames.shape and shifted.dtype == torch.uint8
    padded = F.pad(frames.float(), (2, 2, 2, 2), mode="replicate").to(torch.uint8)
    offsets = set()
    for i in range(16):
        matches = [
            (dy, dx)
            for dy in range(5)
            for dx in range(5)
            if torch.equal(padded[i, :, dy : dy + 12, dx : dx + 12], shifted[i])
        ]
        assert matches, f"frame {i} is not a shifted crop"
        offsets.add(matches[0])
    assert len(offsets) > 3  # each frame gets its own shift


def test_random_shift_pad_zero_and_errors():
    frames = torch.rand(2, 1, 8, 8)
    assert random_shift(frames, pad=0) is frames
    with pytest.raises(ValueError, match=r"\[N, C, H, W\]"):
        random_shift(torch.rand(1, 8, 8))
    with pytest.raises(ValueError, match="pad"):
        random_shift(frames, pad=-1)


def test_encoder_reads_uint8_and_batches():
    encoder = PixelEncoder((3, 48, 48), feature_dim=20)
    frames = torch.randint(0, 255, (2, 5, 3, 48, 48), dtype=torch.uint8)
    out = encoder(frames)
    assert out.shape == (2, 5, 20) and out.abs().max() <= 1  # tanh features
    torch.testing.assert_close(out, encoder(frames.float() / 255.0))
    with pytest.raises(ValueError, match=r"\(3, 48, 48\)"):
        encoder(torch.zeros(1, 3, 64, 64))
