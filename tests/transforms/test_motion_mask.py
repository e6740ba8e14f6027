"""Tests of torchrl_pref.transforms.motion_mask (TorchRL's transform battery + reference checks)."""

from __future__ import annotations

import math
import pickle

import cv2
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler, TensorDictReplayBuffer
from torchrl.envs import (
    CatFrames,
    Compose,
    GymEnv,
    InitTracker,
    PermuteTransform,
    SerialEnv,
    TransformedEnv,
)
from torchrl.envs.utils import check_env_specs

from tests._envs import MovingSquareEnv, textured_background
from torchrl_pref import MotionMaskAugment
from torchrl_pref.transforms.perturbations import ColourJitter, GaussianBlur, RandomOverlay

SIGMAS = (1.0, 2.0)


# --------------------------------------------------------------------- references
def reference_augment(
    frames: np.ndarray,
    sigmas,
    threshold=0.0,
    region="moving",
    starts=None,
    kernel_sizes=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Per-frame NumPy/OpenCV reference for one segment ``[T, C, H, W]``.

    Returns ``([T, K, C, H, W], mask [T, 1, H, W])``. The blur is
    ``cv2.GaussianBlur`` on float32 frames (reflect-101), rounded for uint8.
    """
    steps = frames.shape[0]
    starts = np.zeros(steps, bool) if starts is None else np.asarray(starts, bool)
    if kernel_sizes is None:
        kernel_sizes = [2 * math.ceil(3 * s) + 1 for s in sigmas]
    out = np.empty((steps, len(sigmas), *frames.shape[1:]), frames.dtype)
    masks = np.zeros((steps, 1, *frames.shape[2:]), bool)
    for t in range(steps):
        frame = frames[t].astype(np.float64)
        first = t == 0 or starts[t]
        if not first:
            masks[t, 0] = (np.abs(frame - frames[t - 1].astype(np.float64)) > threshold).any(0)
        use_blur = masks[t] if region == "moving" else ~masks[t]
        use_blur &= not first  # s_0 is kept as it is, for either region
        hwc = np.ascontiguousarray(frames[t].transpose(1, 2, 0).astype(np.float32))
        for k, (sigma, size) in enumerate(zip(sigmas, kernel_sizes, strict=True)):
            blurred = cv2.GaussianBlur(
                hwc, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101
            ).reshape(hwc.shape)
            blurred = blurred.transpose(2, 0, 1)
            if frames.dtype == np.uint8:
                blurred = np.clip(np.floor(blurred + 0.5), 0, 255)
            out[t, k] = np.where(use_blur, blurred, frames[t]).astype(frames.dtype)
    return out, masks


def moving_square_frames(steps=8, channels=3, size=32, seed=0, dtype=torch.uint8):
    """A square that moves one pixel right per step over a static texture."""
    background = textured_background(size, size, channels, seed)
    frames = background.expand(steps, channels, size, size).clone()
    for t in range(steps):
        frames[t, :, 8:14, 4 + t : 10 + t] = 255
    return frames.to(dtype)


def assert_close_levels(actual: torch.Tensor, expected: np.ndarray, dtype) -> None:
    diff = np.abs(actual.double().numpy() - expected.astype(np.float64))
    if dtype == torch.uint8:
        assert diff.max() <= 1, f"max difference {diff.max()} uint8 levels"
    else:
        assert diff.max() <= 1e-3, f"max difference {diff.max()}"


def make_env(**kwargs):
    return TransformedEnv(MovingSquareEnv(), MotionMaskAugment(**kwargs))


# ------------------------------------------------------------------ the battery
class TestMotionMaskAugment:
    """TorchRL's TransformBase battery, plus correctness against references."""

    def test_single_trans_env_check(self):
        check_env_specs(make_env())
        check_env_specs(make_env(mask_key="motion_mask", region="static"))
        env = make_env(out_keys=["aug"], mask_key="m")
        assert env.observation_spec["aug"].shape == (2, 3, 32, 32)
        assert env.observation_spec["aug"].dtype == torch.uint8
        assert env.observation_spec["m"].shape == (1, 32, 32)

    def test_serial_trans_env_check(self):
        env = SerialEnv(2, lambda: make_env(mask_key="motion_mask"))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_parallel_trans_env_check(self, maybe_fork_ParallelEnv):
        env = maybe_fork_ParallelEnv(2, lambda: make_env(mask_key="motion_mask"))
        try:
            check_env_specs(env)
            rollout = env.rollout(5)
            assert rollout["next", "pixels_aug"].shape == (2, 5, 2, 3, 32, 32)
        finally:
            env.close()

    def test_trans_serial_env_check(self):
        env = TransformedEnv(SerialEnv(2, MovingSquareEnv), MotionMaskAugment(mask_key="m"))
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_trans_parallel_env_check(self, maybe_fork_ParallelEnv):
        env = TransformedEnv(
            maybe_fork_ParallelEnv(2, MovingSquareEnv), MotionMaskAugment(mask_key="m")
        )
        try:
            check_env_specs(env)
        finally:
            env.close()

    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
    def test_transform_no_env(self, dtype):
        frames = torch.stack([moving_square_frames(seed=s, dtype=dtype) for s in range(3)])
        td = TensorDict(pixels=frames, batch_size=frames.shape[:2])
        out = MotionMaskAugment(sigmas=SIGMAS, mask_key="mask")(td)
        assert out["pixels_aug"].shape == (3, 8, 2, 3, 32, 32)
        assert out["pixels_aug"].dtype == dtype
        assert out["mask"].shape == (3, 8, 1, 32, 32) and out["mask"].dtype == torch.bool
        for b in range(3):
            expected, mask = reference_augment(frames[b].numpy(), SIGMAS)
            assert_close_levels(out["pixels_aug"][b], expected, dtype)
            assert (out["mask"][b].numpy() == mask).all()

    def test_transform_compose(self):
        frames = moving_square_frames()[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        direct = MotionMaskAugment()(td.clone())
        composed = Compose(MotionMaskAugment())(td.clone())
        assert torch.equal(direct["pixels_aug"], composed["pixels_aug"])

    def test_transform_env(self):
        """A real env: MountainCarContinuous rendered by pygame (400x600)."""
        base = GymEnv("MountainCarContinuous-v0", from_pixels=True, pixels_only=False)
        env = TransformedEnv(
            base,
            Compose(
                PermuteTransform((-1, -3, -2), in_keys=["pixels"]),
                MotionMaskAugment(sigmas=SIGMAS, mask_key="motion_mask"),
            ),
        )
        try:
            env.set_seed(0)
            check_env_specs(env)
            reset = env.reset()
            # reset: no predecessor, so the copies are the frame itself
            assert reset["pixels_aug"].shape == (2, 3, 400, 600)
            assert torch.equal(reset["pixels_aug"], reset["pixels"].expand(2, -1, -1, -1))
            assert not reset["motion_mask"].any()
            # full throttle: after a few steps the car moves by whole pixels
            rollout = env.rollout(15, policy=lambda td: td.set("action", torch.ones(1)))
            step = rollout[-1]
            expected, mask = reference_augment(
                torch.stack([step["pixels"], step["next", "pixels"]]).numpy(), SIGMAS
            )
            moved = step["next", "motion_mask"]
            assert (moved.numpy() == mask[1]).all()
            assert moved.any()  # the car moves
            assert moved.float().mean() < 0.05  # the hills do not
            assert_close_levels(step["next", "pixels_aug"], expected[1], torch.uint8)
        finally:
            env.close()

    def test_transform_model(self):
        frames = moving_square_frames()[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        reader = TensorDictModule(
            lambda x: x.float().mean(dim=(-1, -2, -3)), in_keys=["pixels_aug"], out_keys=["mean"]
        )
        model = nn.Sequential(MotionMaskAugment(), reader)
        out = model(td)
        assert out["mean"].shape == (1, 8, 2)
        assert torch.allclose(out["mean"][0, 0], frames[0, 0].float().mean().expand(2))

    @pytest.mark.parametrize("rbclass", [ReplayBuffer, TensorDictReplayBuffer])
    def test_transform_rb(self, rbclass):
        """Transition samples: ("next", pixels) is diffed with pixels."""
        env = TransformedEnv(MovingSquareEnv(), InitTracker())
        env.set_seed(1)
        data = env.rollout(30, break_when_any_done=False)
        rb = rbclass(
            storage=LazyTensorStorage(100),
            transform=MotionMaskAugment(time_dim=None, mask_key="mask"),
            batch_size=16,
        )
        rb.extend(data)
        sample = rb.sample()
        assert sample["next", "pixels_aug"].shape == (16, 2, 3, 32, 32)
        for i in range(16):
            pair = torch.stack([sample["pixels"][i], sample["next", "pixels"][i]]).numpy()
            expected, mask = reference_augment(pair, SIGMAS)
            assert_close_levels(sample["next", "pixels_aug"][i], expected[1], torch.uint8)
            assert (sample["next", "mask"][i].numpy() == mask[1]).all()
        # frames are stored once, un-augmented: the storage holds no copies
        assert "pixels_aug" not in rb[:].keys(True)

    def test_transform_rb_segments(self):
        """Segments drawn by a SliceSampler, reshaped to [num_slices, T] before augmenting."""
        env = TransformedEnv(MovingSquareEnv(), InitTracker())
        env.set_seed(2)
        data = env.rollout(60, break_when_any_done=False)
        data["episode"] = data["is_init"].squeeze(-1).cumsum(0)
        rb = ReplayBuffer(
            storage=LazyTensorStorage(100),
            sampler=SliceSampler(slice_len=10, traj_key="episode"),
            batch_size=40,
            transform=Compose(lambda td: td.reshape(4, 10), MotionMaskAugment(mask_key="mask")),
        )
        rb.extend(data)
        sample = rb.sample()
        assert sample.batch_size == (4, 10)
        for b in range(4):
            assert (sample["episode"][b] == sample["episode"][b, 0]).all()
            expected, mask = reference_augment(sample["pixels"][b].numpy(), SIGMAS)
            assert_close_levels(sample["pixels_aug"][b], expected, torch.uint8)
            assert (sample["mask"][b].numpy() == mask).all()

    def test_transform_inverse(self):
        pytest.skip("MotionMaskAugment is not invertible: it only adds entries.")

    def test_inverse_is_identity(self):
        td = TensorDict(action=torch.ones(3, 2), batch_size=[3])
        assert MotionMaskAugment().inv(td.clone())["action"].equal(td["action"])

    # ------------------------------------------------------------ semantics
    def test_rollout_matches_segment_layout(self):
        """Inside an env the copies equal the segment layout applied to the rollout."""
        env = TransformedEnv(
            MovingSquareEnv(max_steps=7), Compose(InitTracker(), MotionMaskAugment(mask_key="m"))
        )
        env.set_seed(3)
        rollout = env.rollout(30, break_when_any_done=False)
        assert rollout["is_init"].sum() == 5  # four resets inside the rollout
        segment = rollout.exclude("pixels_aug", "m", "next")
        offline = MotionMaskAugment(mask_key="m")(segment)
        assert torch.equal(offline["pixels_aug"], rollout["pixels_aug"])
        assert torch.equal(offline["m"], rollout["m"])
        starts = rollout["is_init"].squeeze(-1)
        assert not rollout["m"][starts].any()

    def test_partial_resets_in_batched_env(self):
        """Each sub-env's copies follow its own episodes when only some envs reset."""
        env = TransformedEnv(
            SerialEnv(2, [lambda: MovingSquareEnv(max_steps=4), lambda: MovingSquareEnv()]),
            Compose(InitTracker(), MotionMaskAugment()),
        )
        env.set_seed(4)
        rollout = env.rollout(12, break_when_any_done=False)
        for b in range(2):
            traj = rollout[b]
            starts = traj["is_init"].squeeze(-1).numpy()
            expected, _ = reference_augment(traj["pixels"].numpy(), SIGMAS, starts=starts)
            assert_close_levels(traj["pixels_aug"], expected, torch.uint8)
        assert rollout["is_init"][0].sum() == 3 and rollout["is_init"][1].sum() == 1
        env.close()

    def test_first_frame_identity(self):
        frames = moving_square_frames(dtype=torch.float32)[None]
        out = MotionMaskAugment(sigmas=(1.0, 2.0, 3.0))(
            TensorDict(pixels=frames, batch_size=[1, 8])
        )
        assert torch.equal(out["pixels_aug"][0, 0], frames[0, 0].expand(3, -1, -1, -1))

    @pytest.mark.parametrize("flag", ["is_init", "done"])
    def test_episode_boundaries(self, flag):
        frames = moving_square_frames()[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        if flag == "is_init":
            td["is_init"] = torch.zeros(1, 8, 1, dtype=torch.bool)
            td["is_init"][0, 4] = True
        else:
            td["next", "done"] = torch.zeros(1, 8, 1, dtype=torch.bool)
            td["next", "done"][0, 3] = True  # step 3 ends an episode: 4 starts one
        out = MotionMaskAugment(mask_key="m")(td)
        starts = np.zeros(8, bool)
        starts[4] = True
        expected, mask = reference_augment(frames[0].numpy(), SIGMAS, starts=starts)
        assert (out["m"][0].numpy() == mask).all()
        assert not out["m"][0, 4].any() and out["m"][0, 5].any()
        assert torch.equal(out["pixels_aug"][0, 4], frames[0, 4].expand(2, -1, -1, -1))
        assert_close_levels(out["pixels_aug"][0], expected, torch.uint8)

    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
    def test_regions_are_complementary(self, dtype):
        frames = moving_square_frames(dtype=dtype)[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        moving = MotionMaskAugment(mask_key="m")(td.clone())
        static = MotionMaskAugment(mask_key="m", region="static")(td.clone())
        mask = moving["m"].unsqueeze(2)  # broadcast over K and C
        x = frames.unsqueeze(2)
        # where the mask is off, "moving" keeps the frame; where on, "static" does
        everywhere = x.expand_as(moving["pixels_aug"])
        assert torch.equal(torch.where(mask, everywhere, moving["pixels_aug"]), everywhere)
        assert torch.equal(torch.where(mask, static["pixels_aug"], everywhere), everywhere)
        # together they make the fully blurred frame
        full = torch.where(mask, moving["pixels_aug"], static["pixels_aug"])
        expected_static, _ = reference_augment(frames[0].numpy(), SIGMAS, region="static")
        assert_close_levels(static["pixels_aug"][0], expected_static, dtype)
        assert not torch.equal(full[0, 1:], x[0, 1:].expand_as(full[0, 1:]))

    def test_cv2_uint8_reference(self):
        """Against cv2.GaussianBlur on the uint8 frames themselves: within 1 level."""
        frames = moving_square_frames(steps=4)
        out = MotionMaskAugment(sigmas=SIGMAS, region="static", mask_key="m")(
            TensorDict(pixels=frames[None], batch_size=[1, 4])
        )
        # frame 1's static pixels (mask off) are blurred by region="static"
        still = ~out["m"][0, 1, 0].numpy()
        hwc = frames[1].permute(1, 2, 0).numpy()
        for k, sigma in enumerate(SIGMAS):
            size = 2 * math.ceil(3 * sigma) + 1
            ref = cv2.GaussianBlur(hwc, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101)
            copy = out["pixels_aug"][0, 1, k].permute(1, 2, 0).numpy()
            diff = np.abs(copy.astype(int) - ref.astype(int))[still]
            assert still.sum() > 0 and diff.max() <= 1

    @pytest.mark.parametrize("backend", ["numba", "torch"])
    def test_static_region_keeps_frames_without_predecessor(self, backend):
        """s_0, an is_init frame and a frame after done are copied, not blurred."""
        frames = moving_square_frames(steps=8)[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        td["is_init"] = torch.zeros(1, 8, dtype=torch.bool)
        td["is_init"][0, 3] = True
        td["next", "done"] = torch.zeros(1, 8, 1, dtype=torch.bool)
        td["next", "done"][0, 5] = True  # frame 6 starts an episode
        out = MotionMaskAugment(sigmas=SIGMAS, region="static", backend=backend)(td)
        for t in (0, 3, 6):
            assert torch.equal(out["pixels_aug"][0, t], frames[0, t].expand(2, -1, -1, -1)), t
        assert not torch.equal(out["pixels_aug"][0, 1], frames[0, 1].expand(2, -1, -1, -1))

    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
    def test_threshold_mask_is_exact(self, dtype):
        gen = torch.Generator().manual_seed(0)
        frames = torch.randint(0, 256, (1, 6, 3, 20, 24), generator=gen, dtype=torch.uint8)
        frames[0, 1:] = frames[0, :1]
        noise = torch.randint(-20, 21, (5, 3, 20, 24), generator=gen)
        frames[0, 1:] = (frames[0, 1:].int() + noise).clamp(0, 255).to(torch.uint8)
        frames = frames.to(dtype)
        out = MotionMaskAugment(threshold=10, mask_key="m")(
            TensorDict(pixels=frames, batch_size=[1, 6])
        )
        _, mask = reference_augment(frames[0].numpy(), SIGMAS, threshold=10)
        assert (out["m"][0].numpy() == mask).all()
        assert 0.1 < mask[1:].mean() < 0.9

    def test_frame_stacked_pixels(self):
        """CatFrames output (C = stack x channels): each channel blurred, mask is the union."""
        env = TransformedEnv(
            MovingSquareEnv(),
            Compose(
                CatFrames(N=2, dim=-3, in_keys=["pixels"], out_keys=["stacked"]),
                MotionMaskAugment(in_keys=["stacked"], mask_key="m"),
            ),
        )
        env.set_seed(5)
        check_env_specs(env)
        rollout = env.rollout(6)
        assert rollout["stacked_aug"].shape == (6, 2, 6, 32, 32)
        expected, mask = reference_augment(rollout["stacked"].numpy(), SIGMAS)
        assert_close_levels(rollout["stacked_aug"], expected, torch.uint8)
        assert (rollout["m"].numpy() == mask).all()

    def test_time_dim_not_last(self):
        frames = torch.stack([moving_square_frames(seed=s) for s in range(2)])  # [B, T]
        seg = MotionMaskAugment()(TensorDict(pixels=frames, batch_size=[2, 8]))
        tb = TensorDict(pixels=frames.transpose(0, 1), batch_size=[8, 2])
        out = MotionMaskAugment(time_dim=0)(tb)
        assert torch.equal(out["pixels_aug"].transpose(0, 1), seg["pixels_aug"])

    def test_kernel_size_option(self):
        frames = moving_square_frames(dtype=torch.float32)
        out = MotionMaskAugment(sigmas=(2.0,), kernel_size=5)(
            TensorDict(pixels=frames[None], batch_size=[1, 8])
        )["pixels_aug"][0]
        expected, _ = reference_augment(frames.numpy(), (2.0,), kernel_sizes=[5])
        assert_close_levels(out, expected, torch.float32)

    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.float64, torch.bfloat16])
    def test_backends_agree(self, dtype):
        frames = torch.stack([moving_square_frames(seed=s, dtype=dtype) for s in range(2)])
        td = TensorDict(pixels=frames, batch_size=[2, 8])
        a = MotionMaskAugment(backend="numba", mask_key="m")(td.clone())
        b = MotionMaskAugment(backend="torch", mask_key="m")(td.clone())
        assert a["pixels_aug"].dtype == b["pixels_aug"].dtype == dtype
        assert torch.equal(a["m"], b["m"])
        tol = {torch.uint8: 1, torch.bfloat16: 2.0}.get(dtype, 1e-4)
        assert (a["pixels_aug"].double() - b["pixels_aug"].double()).abs().max() <= tol

    def test_deterministic(self):
        frames = moving_square_frames(dtype=torch.float32)[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        aug = MotionMaskAugment()
        assert torch.equal(aug(td.clone())["pixels_aug"], aug(td.clone())["pixels_aug"])

    def test_state_dict_pickle_clone(self):
        aug = MotionMaskAugment(sigmas=(1.5, 2.5), region="static", threshold=3, mask_key="m")
        assert aug.state_dict() == {}
        MotionMaskAugment().load_state_dict(aug.state_dict())
        frames = moving_square_frames()[None]
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        expected = aug(td.clone())
        for copy in (pickle.loads(pickle.dumps(aug)), aug.clone()):
            assert copy.sigmas == aug.sigmas and copy.region == "static"
            assert torch.equal(copy(td.clone())["pixels_aug"], expected["pixels_aug"])
            assert torch.equal(copy(td.clone())["m"], expected["m"])

    def test_missing_key_tolerated(self):
        aug = MotionMaskAugment()
        td = TensorDict(other=torch.zeros(2, 4), batch_size=[2, 4])
        with pytest.raises(KeyError, match="pixels"):
            aug(td.clone())
        aug.set_missing_tolerance(True)
        assert "pixels_aug" not in aug(td.clone())

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            ({"sigmas": (1.0, 0.0)}, ValueError, "sigma"),
            ({"sigmas": (-1.0,)}, ValueError, "sigma"),
            ({"sigmas": ()}, ValueError, "sigmas"),
            ({"region": "edges"}, ValueError, "region='edges'"),
            ({"threshold": -1}, ValueError, "threshold"),
            ({"kernel_size": 4}, ValueError, "kernel_size"),
            ({"kernel_size": (3, 5, 7)}, ValueError, "kernel_size"),
            ({"backend": "cuda"}, ValueError, "backend='cuda'"),
            ({"in_keys": ["a", "b"], "out_keys": ["c"]}, ValueError, "out_keys"),
            ({"in_keys": ["a", "b"], "mask_key": "m"}, ValueError, "mask_key"),
            ({"time_dim": 1.5}, TypeError, "time_dim"),
            ({"out_keys": ["pixels"]}, ValueError, "overwrite"),
        ],
    )
    def test_bad_options(self, kwargs, error, match):
        with pytest.raises(error, match=match):
            MotionMaskAugment(**kwargs)

    @pytest.mark.parametrize(
        "pixels, batch, match",
        [
            (torch.zeros(2, 5, 32, 32, dtype=torch.uint8), [2, 5], r"'pixels'.*\(2, 5, 32, 32\)"),
            (torch.zeros(2, 5, 3, 32, 32, dtype=torch.int64), [2, 5], "dtype torch.int64"),
            (torch.zeros(2, 5, 3, 32, 32, dtype=torch.bool), [2, 5], "dtype torch.bool"),
            (torch.zeros(5, 3, 32, 32), [], "batch_size"),
            (torch.zeros(1, 5, 3, 6, 9), [1, 5], r"kernel size 13.*7x7.*6x9"),
        ],
    )
    def test_bad_input(self, pixels, batch, match):
        with pytest.raises((ValueError, TypeError), match=match):
            MotionMaskAugment()(TensorDict(pixels=pixels, batch_size=batch))

    def test_bad_flag_shape(self):
        td = TensorDict(pixels=moving_square_frames()[None], batch_size=[1, 8])
        td["is_init"] = torch.zeros(1, 8, 2, dtype=torch.bool)
        with pytest.raises(ValueError, match="'is_init'"):
            MotionMaskAugment()(td)

    def test_transition_missing_root_key(self):
        td = TensorDict({("next", "pixels"): moving_square_frames()}, batch_size=[8])
        with pytest.raises(KeyError, match="'pixels'"):
            MotionMaskAugment(time_dim=None)(td)

    @pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
    def test_cuda_matches_cpu(self, dtype):
        frames = torch.stack([moving_square_frames(seed=s, dtype=dtype) for s in range(2)])
        td = TensorDict(pixels=frames, batch_size=[2, 8])
        cpu = MotionMaskAugment(mask_key="m")(td.clone())
        gpu = MotionMaskAugment(mask_key="m")(td.clone().to("cuda"))
        assert gpu["pixels_aug"].device.type == "cuda"
        assert torch.equal(gpu["m"].cpu(), cpu["m"])
        tol = 1 if dtype == torch.uint8 else 1e-3
        assert (gpu["pixels_aug"].cpu().double() - cpu["pixels_aug"].double()).abs().max() <= tol


# ------------------------------------------------------------- property test
@settings(max_examples=25, deadline=None)
@given(
    batch=st.integers(1, 3),
    steps=st.integers(1, 5),
    channels=st.sampled_from([1, 3, 4]),
    height=st.integers(8, 20),
    width=st.integers(8, 20),
    region=st.sampled_from(["moving", "static"]),
    uint8=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_property_random_shapes(batch, steps, channels, height, width, region, uint8, seed):
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(0, 256, (batch, steps, channels, height, width), generator=gen)
    # a static half, so both mask values occur
    frames[:, :, :, : height // 2] = frames[:, :1, :, : height // 2]
    frames = frames.to(torch.uint8 if uint8 else torch.float32)
    sigmas = (1.0, 1.2)
    out = MotionMaskAugment(sigmas=sigmas, region=region, mask_key="m")(
        TensorDict(pixels=frames, batch_size=[batch, steps])
    )
    assert out["pixels_aug"].shape == (batch, steps, 2, channels, height, width)
    assert out["pixels_aug"].dtype == frames.dtype
    for b in range(batch):
        expected, mask = reference_augment(frames[b].numpy(), sigmas, region=region)
        assert (out["m"][b].numpy() == mask).all()
        assert_close_levels(out["pixels_aug"][b], expected, frames.dtype)


class TestRefusedInputs:
    """Inputs the transform refuses, each with an error that names the fault."""

    def test_mask_key_colliding_with_frames_or_copies(self):
        with pytest.raises(ValueError, match="mask_key='pixels'"):
            MotionMaskAugment(mask_key="pixels")
        with pytest.raises(ValueError, match="mask_key='pixels_aug'"):
            MotionMaskAugment(mask_key="pixels_aug")
        with pytest.raises(ValueError, match="repeat a key"):
            MotionMaskAugment(in_keys=["a", "b"], out_keys=["c", "c"])

    def test_channels_last_frames(self):
        frames = torch.zeros(1, 4, 32, 32, 3, dtype=torch.uint8)
        with pytest.raises(ValueError, match="channels-last"):
            MotionMaskAugment(sigmas=(0.5,))(TensorDict(pixels=frames, batch_size=[1, 4]))

    def test_non_finite_float_frames(self):
        frames = torch.zeros(1, 4, 3, 16, 16)
        frames[0, 2, 0, 3, 3] = float("nan")
        with pytest.raises(ValueError, match="non-finite"):
            MotionMaskAugment()(TensorDict(pixels=frames, batch_size=[1, 4]))

    def test_string_sigmas(self):
        with pytest.raises(TypeError, match="string '12'"):
            MotionMaskAugment(sigmas="12")
        with pytest.raises(TypeError, match="number"):
            MotionMaskAugment(sigmas=(1.0, "2"))

    def test_float64_is_computed_in_float64(self):
        frames = moving_square_frames(dtype=torch.float32).double()[None] / 255
        out = MotionMaskAugment(sigmas=SIGMAS)(TensorDict(pixels=frames, batch_size=[1, 8]))
        assert out["pixels_aug"].dtype == torch.float64
        expected, _ = reference_augment(frames[0].numpy(), SIGMAS)
        assert np.abs(out["pixels_aug"][0].numpy() - expected).max() < 1e-6


def test_segments_of_no_step_give_an_empty_result():
    """Measured before: ``start (0) + length (1) exceeds dimension size (0)``."""
    td = TensorDict(pixels=torch.zeros(2, 0, 3, 16, 16, dtype=torch.uint8), batch_size=[2, 0])
    out = MotionMaskAugment(sigmas=(1.0, 2.0), mask_key="mask")(td)
    assert out["pixels_aug"].shape[:2] == (2, 0) and out["pixels_aug"].numel() == 0


def test_frames_that_require_grad_are_refused_by_name():
    """Measured before: ``Can't call numpy() on Tensor that requires grad``."""
    frames = torch.rand(1, 4, 3, 16, 16, requires_grad=True)
    with pytest.raises(ValueError, match=r"'pixels' requires grad.*frames\.detach\(\)"):
        MotionMaskAugment()(TensorDict(pixels=frames, batch_size=[1, 4]))
    out = MotionMaskAugment()(TensorDict(pixels=frames.detach(), batch_size=[1, 4]))
    assert out["pixels_aug"].shape[-3:] == (3, 16, 16)


# ------------------------------------------- perturbations beyond the paper's blur
def reference_perturb(frames: np.ndarray, starts, chains, params, sigmas) -> np.ndarray:
    """OpenCV reference of ``perturbations`` for flattened frames ``[N, C, H, W]``.

    Per frame and copy: ``cv2.GaussianBlur`` where a region blurs, then the jitter's
    affine map (``cv2.convertScaleAbs``-style ``gain * I + offset``), then
    ``cv2.addWeighted`` with the overlay image, rounded and clamped for uint8.
    ``params`` are the factors the transform drew (``draw_parameters``).
    """
    from torchrl_pref.transforms.perturbations import blurs, needs_pointwise

    blur, pointwise = blurs(chains), needs_pointwise(chains)
    n = frames.shape[0]
    out = np.empty((n, len(sigmas), *frames.shape[1:]), np.float64)
    bank = params.bank.double().numpy()
    for i in range(n):
        frame = frames[i].astype(np.float64)
        moved = np.zeros(frames.shape[2:], bool)
        if i > 0 and not starts[i]:
            moved = (np.abs(frame - frames[i - 1].astype(np.float64)) > 0).any(0)
        hwc = np.ascontiguousarray(frames[i].transpose(1, 2, 0).astype(np.float32))
        for k, sigma in enumerate(sigmas):
            size = 2 * math.ceil(3 * sigma) + 1
            blurred = cv2.GaussianBlur(hwc, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101)
            blurred = blurred.reshape(hwc.shape).transpose(2, 0, 1).astype(np.float64)
            result = frame.copy()
            for r, inside in enumerate((moved, ~moved)):
                if starts[i] or i == 0:
                    break  # s_0 is kept
                value = blurred if blur[r] else frame
                if pointwise[r]:
                    gain = params.gain[i, k, r].double().numpy()[:, None, None]
                    offset = params.offset[i, k, r].double().numpy()[:, None, None]
                    value = value * gain + offset
                    a = float(params.alpha[i, k, r])
                    if a > 0:
                        image = bank[int(params.source[i, k])]
                        value = cv2.addWeighted(value, 1 - a, image, a, 0.0)
                result = np.where(inside[None], value, result)
            if frames.dtype == np.uint8:
                result = np.clip(np.floor(result + 0.5), 0, 255)
            out[i, k] = result
    return out


def perturbed_with_parameters(aug, frames: torch.Tensor, seed: int):
    """The transform's output on one segment ``[T, C, H, W]`` and the factors it drew."""
    from torchrl_pref.transforms.perturbations import draw_parameters

    torch.manual_seed(seed)
    out = aug(TensorDict(pixels=frames[None], batch_size=[1, frames.shape[0]]))["pixels_aug"][0]
    torch.manual_seed(seed)
    params = draw_parameters(aug.perturbations, frames, aug.num_copies)
    return out, params


JITTER = ColourJitter(brightness=0.5, contrast=0.5, colour=0.4, shift=0.2)
CHAINS = {
    "static jitter": {"static": [JITTER]},
    "static overlay (frames)": {"static": [RandomOverlay(alpha=(0.3, 0.9))]},
    "static blur + jitter + overlay": {
        "static": [GaussianBlur(), JITTER, RandomOverlay(alpha=0.5)]
    },
    "moving blur, static jitter": {"moving": [GaussianBlur()], "static": [JITTER]},
    "moving overlay": {"moving": [RandomOverlay(alpha=1.0)]},
}


class TestPerturbations:
    """Jitter and overlay per region: TorchRL's battery and the OpenCV reference."""

    @pytest.mark.parametrize("name", list(CHAINS))
    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
    @pytest.mark.parametrize("backend", ["numba", "torch"])
    def test_matches_opencv_reference(self, name, dtype, backend):
        frames = moving_square_frames(dtype=dtype)
        if dtype == torch.float32:
            frames = frames / 255
        aug = MotionMaskAugment(sigmas=SIGMAS, perturbations=CHAINS[name], backend=backend)
        out, params = perturbed_with_parameters(aug, frames, seed=7)
        starts = np.zeros(len(frames), bool)
        expected = reference_perturb(frames.numpy(), starts, aug.perturbations, params, SIGMAS)
        tolerance = 1 if dtype == torch.uint8 else 1e-4
        assert np.abs(out.double().numpy() - expected).max() <= tolerance
        assert not torch.equal(out[1:], frames[1:, None].expand_as(out[1:]))  # it did act

    def test_only_the_named_region_changes_and_s0_is_kept(self):
        frames = moving_square_frames()
        aug = MotionMaskAugment(perturbations={"static": [JITTER]}, mask_key="m")
        out = aug(TensorDict(pixels=frames[None], batch_size=[1, 8]))
        moved = out["m"][0].unsqueeze(1).expand_as(out["pixels_aug"][0])  # [T, K, C, H, W]
        copies = out["pixels_aug"][0]
        plain = frames[:, None].expand_as(copies)
        assert torch.equal(copies[moved], plain[moved])  # moving pixels untouched
        assert not torch.equal(copies[1:][~moved[1:]], plain[1:][~moved[1:]])
        assert torch.equal(copies[0], plain[0])  # the first frame has no mask: copied

    def test_overlay_of_one_replaces_the_region_with_the_bank(self):
        frames = moving_square_frames()
        bank = torch.randint(0, 256, (5, 3, 32, 32), dtype=torch.uint8)
        aug = MotionMaskAugment(
            perturbations={"static": [RandomOverlay(alpha=1.0, textures=bank)]}, mask_key="m"
        )
        out = aug(TensorDict(pixels=frames[None], batch_size=[1, 8]))
        static = ~out["m"][0, 3, 0]
        for k in range(2):
            copy = out["pixels_aug"][0, 3, k]
            matches = [torch.equal(copy[:, static], image[:, static]) for image in bank]
            assert any(matches)

    def test_a_seed_gives_the_same_draws_and_two_copies_differ(self):
        frames = moving_square_frames()[None]
        aug = MotionMaskAugment(perturbations={"static": [JITTER, RandomOverlay()]})
        td = TensorDict(pixels=frames, batch_size=[1, 8])
        torch.manual_seed(3)
        first = aug(td.clone())["pixels_aug"]
        torch.manual_seed(3)
        again = aug(td.clone())["pixels_aug"]
        assert torch.equal(first, again)
        assert not torch.equal(first[0, 1:, 0], first[0, 1:, 1])  # fresh draws per copy
        assert not torch.equal(aug(td.clone())["pixels_aug"], first)  # fresh draws per call

    @pytest.mark.parametrize("dtype", [torch.uint8, torch.float32, torch.bfloat16])
    def test_backends_agree(self, dtype):
        frames = torch.stack([moving_square_frames(seed=s) for s in range(2)]).to(dtype)
        chains = {"moving": [GaussianBlur()], "static": [JITTER, RandomOverlay(alpha=0.4)]}
        outs = []
        for backend in ("numba", "torch"):
            torch.manual_seed(11)
            aug = MotionMaskAugment(perturbations=chains, backend=backend)
            outs.append(aug(TensorDict(pixels=frames, batch_size=[2, 8]))["pixels_aug"])
        assert outs[0].dtype == outs[1].dtype == dtype
        tol = {torch.uint8: 1, torch.bfloat16: 2.0}.get(dtype, 1e-3)
        assert (outs[0].double() - outs[1].double()).abs().max() <= tol

    def test_inside_an_env_and_a_replay_buffer(self, maybe_fork_ParallelEnv):
        bank = torch.randint(0, 256, (4, 3, 32, 32), dtype=torch.uint8)
        chains = {"static": [JITTER, RandomOverlay(alpha=0.5, textures=bank)]}
        check_env_specs(make_env(perturbations=chains, mask_key="m"))
        env = maybe_fork_ParallelEnv(2, lambda: make_env(perturbations=chains))
        try:
            check_env_specs(env)
            assert env.rollout(4)["next", "pixels_aug"].shape == (2, 4, 2, 3, 32, 32)
        finally:
            env.close()
        data = TransformedEnv(MovingSquareEnv(), InitTracker()).rollout(20)
        rb = ReplayBuffer(
            storage=LazyTensorStorage(50),
            transform=MotionMaskAugment(time_dim=None, perturbations=chains),
            batch_size=8,
        )
        rb.extend(data)
        assert rb.sample()["next", "pixels_aug"].shape == (8, 2, 3, 32, 32)

    def test_pickle_clone_and_repr(self):
        bank = torch.randint(0, 256, (2, 3, 32, 32), dtype=torch.uint8)
        aug = MotionMaskAugment(
            perturbations={"static": [GaussianBlur(), RandomOverlay(alpha=1.0, textures=bank)]}
        )
        td = TensorDict(pixels=moving_square_frames()[None], batch_size=[1, 8])
        torch.manual_seed(0)
        expected = aug(td.clone())["pixels_aug"]
        for copy in (pickle.loads(pickle.dumps(aug)), aug.clone()):
            torch.manual_seed(0)
            assert torch.equal(copy(td.clone())["pixels_aug"], expected)
        assert "static: GaussianBlur() + RandomOverlay(alpha=1.0)" in repr(aug)

    def test_blur_removes_a_fine_pattern_that_jitter_keeps(self):
        """What the distractor study relies on: a 1-px checkerboard's contrast is gone
        after the paper's blur (sigma 1-2) and kept by a jitter; a smooth colour is kept
        by the blur and changed by the jitter."""
        size = 32
        yy, xx = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
        board = (((yy + xx) % 2) * 80 + 90).to(torch.uint8).expand(8, 3, size, size).clone()
        board[:, 0] += 40  # warm: red above blue, everywhere
        frames = board.clone()
        for t in range(8):
            frames[t, :, 2:6, t : t + 4] = 255  # a small moving square
        td = TensorDict(pixels=frames[None], batch_size=[1, 8])
        blurred = MotionMaskAugment(region="static")(td.clone())["pixels_aug"][0, 1:, :, :, 16:]
        jittered = MotionMaskAugment(perturbations={"static": [JITTER]})(td.clone())
        jittered = jittered["pixels_aug"][0, 1:, :, :, 16:]
        pattern = frames[1:, None, :, 16:].float()

        def checker_amplitude(x):  # difference of the two phases, per copy
            x = x.float()
            odd = ((yy[16:] + xx[16:]) % 2).bool()
            return (x[..., odd].mean(-1) - x[..., ~odd].mean(-1)).abs().mean().item()

        assert checker_amplitude(pattern) == pytest.approx(80)
        assert checker_amplitude(blurred) < 10
        assert checker_amplitude(jittered) > 30
        red_minus_blue = lambda x: (x[..., 0, :, :].float() - x[..., 2, :, :].float()).mean()  # noqa: E731
        assert abs(red_minus_blue(blurred) - red_minus_blue(pattern)) < 2
        changes = (red_minus_blue(jittered[:, k]) for k in range(2))
        assert max(abs(c - red_minus_blue(pattern)) for c in changes) > 5

    @pytest.mark.parametrize(
        "kwargs, error, match",
        [
            (
                {"region": "static", "perturbations": {"static": [GaussianBlur()]}},
                ValueError,
                "give one",
            ),
            ({"perturbations": {"edges": [GaussianBlur()]}}, ValueError, "region='edges'"),
            (
                {"perturbations": {"static": [RandomOverlay(), GaussianBlur()]}},
                ValueError,
                "in the order",
            ),
            ({"perturbations": {"static": [JITTER, JITTER]}}, ValueError, "at most once"),
            ({"perturbations": {"static": ["blur"]}}, TypeError, "'blur'"),
            ({"perturbations": {}}, ValueError, "perturbations must map"),
        ],
    )
    def test_bad_options(self, kwargs, error, match):
        with pytest.raises(error, match=match):
            MotionMaskAugment(**kwargs)

    @pytest.mark.parametrize(
        "make, match",
        [
            (lambda: ColourJitter(brightness=1.5), "ColourJitter.brightness"),
            (lambda: ColourJitter(shift=-0.1), "ColourJitter.shift"),
            (lambda: RandomOverlay(alpha=0.0), "RandomOverlay.alpha"),
            (lambda: RandomOverlay(alpha=(0.8, 0.2)), "RandomOverlay.alpha"),
            (lambda: RandomOverlay(textures=torch.zeros(3, 32, 32)), r"\[M, C, H, W\]"),
            (lambda: RandomOverlay(textures=torch.zeros(0, 3, 8, 8)), "at least one image"),
        ],
    )
    def test_bad_perturbation_arguments(self, make, match):
        with pytest.raises(ValueError, match=match):
            make()

    def test_a_bank_of_another_shape_is_refused_by_shape(self):
        bank = torch.zeros(2, 1, 32, 32, dtype=torch.uint8)
        aug = MotionMaskAugment(perturbations={"static": [RandomOverlay(textures=bank)]})
        td = TensorDict(pixels=moving_square_frames()[None], batch_size=[1, 8])
        with pytest.raises(ValueError, match=r"textures \(2, 1, 32, 32\).*\(3, 32, 32\)"):
            aug(td)


@pytest.mark.parametrize("backend", ["numba", "torch"])
def test_first_frame_static_perturbs_a_frame_without_predecessor_whole(backend):
    """``first_frame="static"``: s_0's empty mask makes it all static (cv2's blur of the
    whole frame); the other frames are as with ``"keep"``, which copies s_0."""
    frames = moving_square_frames()
    td = TensorDict(pixels=frames[None], batch_size=[1, 8])
    keep = MotionMaskAugment(region="static", backend=backend)(td.clone())["pixels_aug"][0]
    aug = MotionMaskAugment(region="static", backend=backend, first_frame="static")
    out = aug(td.clone())["pixels_aug"][0]
    assert torch.equal(out[1:], keep[1:])
    assert torch.equal(keep[0], frames[0].expand(2, -1, -1, -1))
    hwc = frames[0].permute(1, 2, 0).float().numpy()
    for k, sigma in enumerate(SIGMAS):
        size = 2 * math.ceil(3 * sigma) + 1
        expected = cv2.GaussianBlur(hwc, (size, size), sigma, borderType=cv2.BORDER_REFLECT_101)
        expected = np.clip(np.floor(expected + 0.5), 0, 255).transpose(2, 0, 1)
        assert np.abs(out[0, k].double().numpy() - expected).max() <= 1
    moving = MotionMaskAugment(backend=backend, first_frame="static")(td.clone())["pixels_aug"]
    assert torch.equal(moving[0, 0], frames[0].expand(2, -1, -1, -1))  # nothing moved in s_0
    with pytest.raises(ValueError, match="first_frame='all'"):
        MotionMaskAugment(first_frame="all")
