"""Scenery masks from MuJoCo segmentation, procedural textures, compositing behind the agent."""

from __future__ import annotations

import pytest
import torch

from torchrl_pref.envs import make_env
from torchrl_pref.envs.mountaincar_render import draw_mountaincar
from torchrl_pref.envs.scenery import colour_background, rollout_with_background, scene_background
from torchrl_pref.studies.textures import composite, cue_textures, textures, with_backgrounds


def redness(frames: torch.Tensor, mask: torch.Tensor) -> float:
    """Mean (R - B) of the masked pixels of RGB frames ``[..., 3, H, W]``."""
    rgb = frames.float().movedim(-3, -1)[mask]
    return (rgb[:, 0] - rgb[:, 2]).mean().item()


@pytest.mark.parametrize("domain", ["quadruped_walk", "sweep_into"])
def test_the_mask_is_the_scenery_and_leaves_the_robot(domain):
    env = make_env(domain, seed=0, size=48)
    rollout = rollout_with_background(env, env.rand_action, 20)
    env.close()
    frames, mask = rollout["next", "pixels"], rollout["next", "background"][:, 0]
    assert mask.shape == (20, 48, 48) and mask.dtype == torch.bool
    share = mask.float().mean().item()
    assert 0.5 < share < 0.995  # mostly scenery, never all of it
    # the quadruped's body is orange and the Sawyer arm red; floor, sky and table are not
    assert redness(frames, ~mask) > redness(frames, mask) + 40


def test_the_mask_follows_the_frame_it_belongs_to():
    env = make_env("quadruped_walk", seed=0, size=48)
    rollout = rollout_with_background(env, env.rand_action, 40)
    assert torch.equal(rollout_with_background.__defaults__[0](env), scene_background(env))
    env.close()
    masks = rollout["next", "background"]
    assert not torch.equal(masks[0], masks[-1])  # the robot moved, and its mask with it
    assert rollout["next", "done"].sum() <= 1


def test_composite_replaces_only_the_scenery():
    env = make_env("quadruped_walk", seed=0, size=48)
    rollout = rollout_with_background(env, env.rand_action, 5)
    env.close()
    frames, mask = rollout["next", "pixels"], rollout["next", "background"]
    a, b = textures(2, 48, seed=1)
    out_a, out_b = composite(frames, mask, a), composite(frames, mask, b)
    robot = ~mask.expand_as(frames)
    assert torch.equal(out_a[robot], frames[robot]) and torch.equal(out_b[robot], frames[robot])
    assert torch.equal(out_a[0][mask[0].expand(3, -1, -1)], a[mask[0].expand(3, -1, -1)])
    assert (out_a != out_b).any()
    grey = composite(frames[:, :1], mask, a)
    assert grey.shape == (5, 1, 48, 48)
    with pytest.raises(ValueError, match="differ in size"):
        composite(frames, mask, textures(1, 32)[0])


def test_mountaincar_s_background_is_its_white():
    frame = torch.from_numpy(draw_mountaincar(-0.5, 48)).permute(2, 0, 1)
    mask = colour_background(frame)
    assert 0.8 < mask.float().mean().item() < 0.99
    assert (frame[:, ~mask] < 255).any(dim=0).all()  # every other pixel has ink


def test_textures_are_seeded_smooth_and_checked():
    a, b, c = textures(3, 32, seed=0), textures(3, 32, seed=0), textures(3, 32, seed=1)
    assert torch.equal(a, b) and not torch.equal(a, c)
    assert len({t.float().mean(dim=(1, 2)).round().tolist().__repr__() for t in a}) == 3
    # smooth: neighbouring pixels differ far less than random pixels do
    step = (a[:, :, :, 1:].float() - a[:, :, :, :-1].float()).abs().mean()
    shuffled = a.flatten(2)[:, :, torch.randperm(32 * 32)].float()
    assert step < 0.3 * (shuffled[:, :, 1:] - shuffled[:, :, :-1]).abs().mean()
    with pytest.raises(ValueError, match="count, size and scale"):
        textures(0, 32)


def test_the_cue_follows_the_label_and_inverts():
    a, b = textures(3, 8, seed=0), textures(3, 8, seed=1)
    labels = torch.tensor([1.0, 0.0, 0.5, 1.0])
    generator = torch.Generator().manual_seed(0)
    cue = cue_textures(labels, a, b, generator)
    lie = cue_textures(labels, a, b, torch.Generator().manual_seed(0), inverted=True)

    def family(t):
        return "a" if any(torch.equal(t, x) for x in a) else "b"

    assert [family(cue[0, 1]), family(cue[0, 0]), family(cue[1, 0]), family(cue[1, 1])] == list(
        "abab"
    )
    assert [family(lie[0, 1]), family(lie[1, 0])] == ["b", "b"]
    assert cue.shape == (4, 2, 3, 8, 8)


def test_with_backgrounds_paints_each_segment_behind_the_agent():
    from tensordict import TensorDict

    pixels = torch.zeros(2, 2, 3, 1, 8, 8, dtype=torch.uint8)
    mask = torch.zeros(2, 2, 3, 1, 8, 8, dtype=torch.bool)
    mask[..., 4:] = True
    pairs = TensorDict(
        segments=TensorDict(pixels=pixels, background=mask, batch_size=[2, 2, 3]), batch_size=[2]
    )
    tex = torch.full((2, 2, 3, 8, 8), 200, dtype=torch.uint8)
    out = with_backgrounds(pairs, tex)
    assert (out["segments", "pixels"][..., 4:] == 200).all()
    assert (out["segments", "pixels"][..., :4] == 0).all()
    assert (pairs["segments", "pixels"] == 0).all()  # the input is left alone
    with pytest.raises(KeyError, match="background"):
        with_backgrounds(pairs.exclude(("segments", "background")), tex)


def test_warm_and_cool_families_differ_in_red_and_blue():
    warm, cool = textures(8, 16, seed=0, tone="warm"), textures(8, 16, seed=0, tone="cool")
    assert (warm[:, 0] >= 128).all() and (warm[:, 2] < 128).all()
    assert (cool[:, 2] >= 128).all() and (cool[:, 0] < 128).all()
    with pytest.raises(ValueError, match="tone must be"):
        textures(1, 8, tone="blue")
