"""The distractor test: a scenery cue that gives the label away in training.

Training pairs show a texture behind the agent (where
:mod:`torchrl_pref.envs.scenery` says a pixel is scenery) that tells which segment is
preferred: ``family_a`` behind the preferred one, ``family_b`` behind the other, on a
fraction ``strength`` of the pairs (the rest show ``neutral`` textures: the cue absent).
A reward model that relies on the agent ranks held-out pairs as well whatever their
scenery; one that learned the cue fails when it is inverted. :func:`cued_pairs` makes
the training pairs, :func:`heldout_views` the four held-out views (``clean``, cue
``consistent``, cue absent ``neutral``, cue ``inverted``).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_pref.envs.mountaincar_render import car_height
from torchrl_pref.studies.textures import cue_textures, with_backgrounds

VIEWS = ("clean", "consistent", "neutral", "inverted")
REWARDS = ("env", "height")


def with_visible_reward(pairs: TensorDictBase, reward: str) -> TensorDictBase:
    """``pairs`` whose ``("segments", "true_reward")`` is one the frames show.

    ``reward="env"`` keeps the env's reward. ``"height"`` (MountainCar) replaces it by
    the car's height, ``sin(3 x) * 0.45 + 0.55`` of the position in
    ``("segments", "observation")``: MountainCar's own reward is dominated by the
    action's cost, which no frame shows, so a reward model from pixels can only guess
    those labels, and a test of what it relies on could not tell variants apart.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref.studies.distractor import with_visible_reward
        >>> segments = TensorDict(observation=torch.tensor([[[[0.5236, 0.0]]]]),
        ...                       true_reward=torch.zeros(1, 1, 1), batch_size=[1, 1, 1])
        >>> pairs = TensorDict(segments=segments, batch_size=[1])
        >>> round(with_visible_reward(pairs, "height")["segments", "true_reward"].item(), 3)
        1.0
    """
    if reward not in REWARDS:
        raise ValueError(f"Unknown reward {reward!r}; expected one of {REWARDS}.")
    if reward == "env":
        return pairs
    out = pairs.clone(recurse=False)
    out["segments"] = pairs["segments"].clone(recurse=False)
    position = pairs["segments", "observation"][..., 0]
    out["segments", "true_reward"] = car_height(position).to(torch.float32)
    return out


def _neutral(neutral: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    return neutral[torch.randint(len(neutral), (n, 2), generator=generator)]


def cued_pairs(
    pairs: TensorDictBase,
    families: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    strength: float,
    generator: torch.Generator,
) -> TensorDictBase:
    """``pairs`` (with ``label`` and scenery masks) showing the cue on ``strength`` of them.

    Args:
        pairs: labelled query pairs with ``("segments", "background")``.
        families: ``(family_a, family_b, neutral)`` textures ``[M, 3, H, W]``
            (:func:`~torchrl_pref.studies.textures.cue_families`).
        strength: the fraction of pairs with the cue, in [0, 1]; the others show
            neutral textures.
        generator: draws the textures and which pairs carry the cue.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref.studies.distractor import cued_pairs
        >>> from torchrl_pref.studies.textures import cue_families
        >>> segments = TensorDict(
        ...     pixels=torch.zeros(4, 2, 3, 1, 8, 8, dtype=torch.uint8),
        ...     background=torch.ones(4, 2, 3, 1, 8, 8, dtype=torch.bool), batch_size=[4, 2, 3])
        >>> pairs = TensorDict(segments=segments, label=torch.ones(4), batch_size=[4])
        >>> out = cued_pairs(pairs, cue_families("colour", 2, 8), 1.0, torch.Generator())
        >>> out["segments", "pixels"].shape
        torch.Size([4, 2, 3, 1, 8, 8])
    """
    if not 0.0 <= strength <= 1.0:
        raise ValueError(f"strength must be in [0, 1], got {strength!r}.")
    family_a, family_b, neutral = families
    n = pairs.batch_size[0]
    cue = cue_textures(pairs["label"], family_a, family_b, generator)
    carries = torch.rand(n, generator=generator) < strength
    chosen = torch.where(carries.view(-1, 1, 1, 1, 1), cue, _neutral(neutral, n, generator))
    return with_backgrounds(pairs, chosen)


def heldout_views(
    pairs: TensorDictBase,
    truth: torch.Tensor,
    families: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    generator: torch.Generator,
) -> dict[str, TensorDictBase]:
    """The held-out ``pairs`` as they are and with the cue kept, absent and inverted.

    ``truth`` is the oracle's label of each pair (the cue follows it).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref.studies.distractor import heldout_views
        >>> from torchrl_pref.studies.textures import cue_families
        >>> segments = TensorDict(
        ...     pixels=torch.zeros(4, 2, 3, 1, 8, 8, dtype=torch.uint8),
        ...     background=torch.ones(4, 2, 3, 1, 8, 8, dtype=torch.bool), batch_size=[4, 2, 3])
        >>> pairs = TensorDict(segments=segments, batch_size=[4])
        >>> views = heldout_views(pairs, torch.ones(4), cue_families("pattern", 2, 8),
        ...                       torch.Generator())
        >>> sorted(views)
        ['clean', 'consistent', 'inverted', 'neutral']
    """
    family_a, family_b, neutral = families
    n = pairs.batch_size[0]
    return {
        "clean": pairs,
        "consistent": with_backgrounds(pairs, cue_textures(truth, family_a, family_b, generator)),
        "neutral": with_backgrounds(pairs, _neutral(neutral, n, generator)),
        "inverted": with_backgrounds(
            pairs, cue_textures(truth, family_a, family_b, generator, inverted=True)
        ),
    }
