import numpy as np
import pytest
import torch

from torchrl_pref.record.video import pair_frames, write_mp4, write_query_clip


def test_pair_frames_scales_by_repetition_and_places_the_segments_side_by_side():
    pixels = torch.zeros(2, 3, 1, 5, 5, dtype=torch.uint8)
    pixels[0, :, 0, 2, 3] = 200  # one bright pixel in the left segment
    pixels[1, 1, 0, 0, 0] = 90  # one in the right segment, at step 1
    clip = pair_frames(pixels, scale=3, gap=2)
    assert clip.shape == (3, 16, 32, 3)  # 15 + 1 row of padding; 15 + 2 + 15 = 32 columns
    assert (clip[:, 6:9, 9:12] == 200).all()  # the pixel became a sharp 3x3 block
    assert clip[:, 6:9, 9:12].sum() == clip[:, :15, :15].sum()  # and nothing else is bright
    assert (clip[:, :15, 15:17] == 255).all() and (clip[:, 15] == 255).all()
    assert (clip[1, 0:3, 17:20] == 90).all() and (clip[0, 0:3, 17:20] == 0).all()


def test_pair_frames_keeps_rgb_channels():
    pixels = torch.zeros(2, 1, 3, 4, 4, dtype=torch.uint8)
    pixels[:, :, 0] = 255  # red
    clip = pair_frames(pixels, scale=1, gap=0)
    assert (clip[..., 0] == 255).all() and (clip[..., 1:] == 0).all()


@pytest.mark.parametrize(
    "pixels, match",
    [
        (torch.zeros(3, 2, 1, 4, 4, dtype=torch.uint8), r"\[2, T, C, H, W\]"),
        (torch.zeros(2, 2, 2, 4, 4, dtype=torch.uint8), "C = 1 or 3"),
        (torch.zeros(2, 2, 1, 4, 4), "uint8"),
    ],
)
def test_pair_frames_rejects_bad_input(pixels, match):
    with pytest.raises(ValueError, match=match):
        pair_frames(pixels)


def test_clip_is_h264_and_decodes_to_the_frames_written(tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    pixels = torch.zeros(2, 12, 1, 16, 16, dtype=torch.uint8)
    for t in range(12):  # a bright bar moving right in the left clip
        pixels[0, t, 0, :, t] = 255
    path = write_query_clip(pixels, tmp_path / "q.mp4", fps=10, scale=2)
    reader = imageio_ffmpeg.read_frames(str(path))
    meta = next(reader)
    frames = [
        np.frombuffer(f, np.uint8).reshape(meta["size"][1], meta["size"][0], 3) for f in reader
    ]
    assert meta["codec"] == "h264" and meta["fps"] == 10 and len(frames) == 12
    expected = pair_frames(pixels, scale=2)
    for got, want in zip(frames, expected, strict=True):
        assert np.abs(got.astype(int) - want.astype(int)).mean() < 8  # lossy, but the same picture
    assert not list(tmp_path.glob(".*tmp*"))  # written beside and moved into place


def test_write_mp4_rejects_odd_sizes(tmp_path):
    with pytest.raises(ValueError, match="even"):
        write_mp4(np.zeros((2, 5, 6, 3), np.uint8), tmp_path / "x.mp4")


# ------------------------------------ the video's way into wandb: moviepy installed or not
class WandbLogger:
    """What log_rollout_video reads of torchrl's WandbLogger (it goes by the class name)."""

    def __init__(self) -> None:
        self.videos, self.rows, self.metrics = [], [], {}
        logger = self

        class Experiment:
            def log(self, row, **kwargs):
                logger.rows.append((row, kwargs))

            def define_metric(self, name, step_metric=None):
                logger.metrics[name] = step_metric

        self.experiment = Experiment()

    def log_video(self, tag, video, step=None):
        self.videos.append((tag, tuple(video.shape), step))


class FakeVideo:
    def __init__(self, data, format=None):
        self.data, self.format = data, format


@pytest.fixture
def fake_wandb(monkeypatch):
    import sys
    import types

    from torchrl.record.loggers import wandb as torchrl_wandb

    monkeypatch.setitem(sys.modules, "wandb", types.SimpleNamespace(Video=FakeVideo))

    def with_moviepy(installed: bool):
        monkeypatch.setattr(torchrl_wandb, "_has_moviepy", installed, raising=False)

    return with_moviepy


@pytest.mark.parametrize("tag, step_key", [("eval/video", "eval/step"), ("video", "step")])
def test_without_moviepy_wandb_gets_the_mp4_at_the_run_s_step(tmp_path, fake_wandb, tag, step_key):
    """torchrl's log_video needs moviepy (not a dependency): the mp4 goes to wandb itself,
    filed under the group's step as torchrl files every scalar ("eval/step": frames)."""
    from torchrl_pref.record.video import log_rollout_video

    fake_wandb(False)
    logger = WandbLogger()
    path = log_rollout_video(logger, torch.zeros(6, 1, 8, 8, dtype=torch.uint8), tag, 1200,
                             tmp_path / "eval.mp4")  # fmt: skip
    assert logger.videos == [] and len(logger.rows) == 1
    row, kwargs = logger.rows[0]
    assert set(row) == {tag, step_key} and row[step_key] == 1200 and kwargs == {}
    assert row[tag].data == str(path) and row[tag].format == "mp4" and path.stat().st_size > 0
    assert logger.metrics == {tag: step_key}


def test_with_moviepy_wandb_gets_the_frames_through_torchrl(tmp_path, fake_wandb):
    from torchrl_pref.record.video import log_rollout_video

    fake_wandb(True)
    logger = WandbLogger()
    pixels = torch.zeros(6, 1, 8, 8, dtype=torch.uint8)
    path = log_rollout_video(logger, pixels, "eval/video", 1200, tmp_path / "eval.mp4")
    assert logger.rows == [] and logger.videos == [("eval/video", (1, 6, 1, 8, 8), 1200)]
    assert path.stat().st_size > 0  # the mp4 is written either way


def test_ffmpeg_never_writes_through_a_link_at_the_temporary_name(tmp_path):
    """ffmpeg opens the temporary file by name: a link planted there is refused instead.
    Measured before: the clip was encoded into the link's target, outside the directory."""
    pytest.importorskip("imageio_ffmpeg")
    from torchrl_pref.data.integrity import IntegrityError

    outside = tmp_path / "outside"
    outside.mkdir()
    (tmp_path / "queries").mkdir()
    (tmp_path / "queries" / ".clip.mp4.tmp.mp4").symlink_to(outside / "clip.mp4")
    with pytest.raises(IntegrityError, match=r"\.clip\.mp4\.tmp\.mp4 is a symbolic link"):
        write_mp4(np.zeros((2, 8, 8, 3), np.uint8), tmp_path / "queries" / "clip.mp4")
    assert list(outside.iterdir()) == []
