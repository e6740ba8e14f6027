"""Scenery: which pixels of a frame show what does not move with the agent.

The paper argues that its augmentation makes the reward model ignore what does not
move with the agent. The distractor test of the reward-recovery study checks that
directly: it swaps the scenery of every frame for a texture that changes between
episodes. That needs, per frame, the pixels that show scenery:

* the MuJoCo domains: MuJoCo's segmentation rendering gives every pixel's geom; a
  pixel is scenery when it shows the sky or a geom welded to the world (floor,
  table, walls: ``model.body_weldid == 0``), so the robot and the objects it moves
  stay (:func:`scene_background`, rendered at the env's frame size and camera);
* MountainCar: its background is one colour (white), so scenery is where the frame
  is white (:func:`colour_background`).

The distractor textures that replace it live in :mod:`torchrl_pref.studies.textures`.
"""

from __future__ import annotations

from typing import cast

import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase
from torchrl.envs.utils import step_mdp


def static_geoms(model) -> np.ndarray:
    """Per geom: welded to the world (scenery) or not."""
    return model.body_weldid[model.geom_bodyid] == 0


def scenery_mask(segmentation: np.ndarray, static: np.ndarray) -> np.ndarray:
    ids, types = segmentation[..., 0], segmentation[..., 1]
    import mujoco

    geom = types == mujoco.mjtObj.mjOBJ_GEOM
    known = np.where(geom & (ids >= 0), ids, 0)
    return (ids < 0) | (geom & static[known])


def scene_background(env: EnvBase) -> torch.Tensor:
    """The scenery pixels ``[size, size]`` (bool) of the frame ``env`` shows now.

    ``env`` is a ``make_env("quadruped_walk" | "sweep_into", ...)`` env; the mask is
    rendered with MuJoCo's segmentation at the env's frame size and camera (and
    turned like sweep-into's frames).

    Examples:
        >>> from torchrl_pref.envs import make_env
        >>> env = make_env("quadruped_walk", seed=0, size=32)
        >>> td = env.reset()
        >>> mask = scene_background(env)
        >>> mask.shape, bool(mask.any()), bool((~mask).any())  # floor and sky, and the robot
        (torch.Size([32, 32]), True, True)
    """
    base = env.base_env
    size = env.observation_spec["pixels"].shape[-1]
    inner = getattr(base, "_env", None)
    physics = getattr(inner, "physics", None)
    if physics is not None:  # dm_control
        camera = getattr(inner, "_render_kwargs", {}).get("camera_id", 0)  # the frames' camera
        segmentation = physics.render(size, size, camera_id=camera, segmentation=True)
        return torch.from_numpy(scenery_mask(segmentation, static_geoms(physics.model)))
    while inner is not None and not hasattr(inner, "segmentation"):
        inner = getattr(inner, "env", None)  # gymnasium's wrappers, down to the package's
    if inner is not None:  # Meta-World
        return torch.from_numpy(np.ascontiguousarray(inner.segmentation()[::-1, ::-1]))
    raise TypeError(
        f"scene_background needs a make_env quadruped_walk or sweep_into env, got {type(base)}."
    )


def colour_background(pixels: torch.Tensor, colour: int = 255) -> torch.Tensor:
    """Pixels ``[..., C, H, W]`` whose every channel equals ``colour``: ``[..., H, W]`` bool.

    Examples:
        >>> frame = torch.full((1, 4, 4), 255, dtype=torch.uint8)
        >>> frame[0, 1, 1] = 0
        >>> colour_background(frame).sum().item()
        15
    """
    return (pixels == colour).all(dim=-3)


def rollout_with_background(
    env: EnvBase, policy, max_steps: int, background=scene_background
) -> TensorDictBase:
    """``env.rollout(max_steps, policy)`` plus ``("next", "background")``: each frame's scenery.

    The mask is that of ``("next", "pixels")`` (the frame after the action), taken by
    ``background(env)`` after every step; the episode ends at the first ``done``.
    """
    td = env.reset()
    steps, masks = [], []
    for _ in range(max_steps):
        td = env.step(policy(td))
        masks.append(background(env))
        steps.append(td.clone())
        if td["next", "done"].any():
            break
        td = step_mdp(td)
    # tensordict overrides torch.stack for TensorDicts; torch's stubs only know tensors
    rollout = cast(TensorDictBase, torch.stack(steps))
    rollout["next", "background"] = torch.stack(masks).unsqueeze(-3)
    return rollout
