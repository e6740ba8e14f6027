"""The distractor test: a scenery cue that gives the label away in training.

Training pairs show a texture behind the agent (where
:mod:`torchrl_pref.envs.scenery` says a pixel is scenery) that tells which segment is
preferred: ``family_a`` behind the preferred one, ``family_b`` behind the other, on a
fraction ``strength`` of the pairs (the rest show ``neutral`` textures: the cue absent).
A reward model that relies on the agent ranks held-out pairs as well whatever their
scenery; one that learned the cue fails when it is inverted. :func:`cued_pairs` makes
the training pairs, :func:`heldout_views` the four held-out views (``clean``, cue
``consistent``, cue absent ``neutral``, cue ``inverted``).

Those views draw the two segments' textures independently, so the texture difference
between the segments of a pair can bury the agent whatever the cue does.
:func:`paired_views` puts one base texture behind both segments of a pair and changes
only the cue between its views (``paired_kept``, ``paired_absent``, ``paired_inverted``),
and :func:`flip_rate` is, per model, the share of pairs whose predicted order changes
when only the cue is swapped: 0 for a reward that ignores the cue, whatever its accuracy.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from torchrl_pref.envs.mountaincar_render import car_height
from torchrl_pref.studies.textures import cue_textures, with_backgrounds

VIEWS = ("clean", "consistent", "neutral", "inverted")
PAIRED_VIEWS = ("paired_kept", "paired_absent", "paired_inverted")
#: How the training pairs' cue relates to their labels: it follows the label, or it is
#: drawn independently of it (a control: a cue that is present but tells nothing).
CUE_MODES = ("label", "decorrelated")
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
    mode: str = "label",
) -> TensorDictBase:
    """``pairs`` (with ``label`` and scenery masks) showing the cue on ``strength`` of them.

    Args:
        pairs: labelled query pairs with ``("segments", "background")``.
        families: ``(family_a, family_b, neutral)`` textures ``[M, 3, H, W]``
            (:func:`~torchrl_pref.studies.textures.cue_families`).
        strength: the fraction of pairs with the cue, in [0, 1]; the others show
            neutral textures.
        generator: draws the textures and which pairs carry the cue.
        mode: ``"label"``: ``family_a`` behind the preferred segment; ``"decorrelated"``:
            behind a segment drawn at random, so the cue is there but says nothing.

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
    if mode not in CUE_MODES:
        raise ValueError(f"Unknown cue mode {mode!r}; expected one of {CUE_MODES}.")
    family_a, family_b, neutral = families
    n = pairs.batch_size[0]
    labels = pairs["label"]
    if mode == "decorrelated":
        labels = (torch.rand(n, generator=generator) < 0.5).to(labels.dtype)
    cue = cue_textures(labels, family_a, family_b, generator)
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


def paired_views(
    pairs: TensorDictBase,
    truth: torch.Tensor,
    families: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    generator: torch.Generator,
) -> dict[str, TensorDictBase]:
    """Held-out views in which only the cue changes: one draw ``i`` per pair.

    ``paired_kept``: ``family_a[i]`` behind the segment ``truth`` prefers, ``family_b[i]``
    behind the other (a tie: behind the second and the first); ``paired_inverted``: the
    same two textures swapped; ``paired_absent``: ``neutral[i]`` behind both. With
    paired families (``cue_families(..., paired=True)``) the three textures of ``i``
    share their base, so the views differ by the cue alone.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref.studies.textures import cue_families
        >>> segments = TensorDict(
        ...     pixels=torch.zeros(3, 2, 2, 1, 8, 8, dtype=torch.uint8),
        ...     background=torch.ones(3, 2, 2, 1, 8, 8, dtype=torch.bool), batch_size=[3, 2, 2])
        >>> pairs = TensorDict(segments=segments, batch_size=[3])
        >>> views = paired_views(pairs, torch.tensor([1.0, 0.0, 1.0]),
        ...                      cue_families("colour", 4, 8, paired=True), torch.Generator())
        >>> kept, inverted = views["paired_kept"], views["paired_inverted"]
        >>> bool((kept["segments", "pixels"].flip(1) == inverted["segments", "pixels"]).all())
        True
    """
    family_a, family_b, neutral = families
    if not family_a.shape[0] == family_b.shape[0] == neutral.shape[0]:
        raise ValueError(
            "paired views need families of one size (texture i of each shares a base): got "
            f"{family_a.shape[0]}, {family_b.shape[0]} and {neutral.shape[0]} textures."
        )
    n = pairs.batch_size[0]
    i = torch.randint(family_a.shape[0], (n,), generator=generator)
    first_preferred = (truth < 0.5).view(n, 1, 1, 1)
    a, b = family_a[i], family_b[i]
    kept = torch.stack(
        [torch.where(first_preferred, a, b), torch.where(first_preferred, b, a)], dim=1
    )
    return {
        "paired_kept": with_backgrounds(pairs, kept),
        "paired_absent": with_backgrounds(pairs, neutral[i].unsqueeze(1).expand_as(kept)),
        "paired_inverted": with_backgrounds(pairs, kept.flip(1)),
    }


def flip_rate(kept: torch.Tensor, inverted: torch.Tensor) -> float:
    """The share of pairs whose predicted order changes between two views of them.

    ``kept`` and ``inverted`` are the segment returns ``[N, 2]``
    (:func:`torchrl_pref.feedback.scores.segment_returns`) of two
    :func:`paired_views` of the same pairs, which differ by which segment the cue is
    behind: a reward that ignores the cue orders every pair the same way in both (0.0),
    one that follows the cue alone flips every pair (1.0). A pair scored equal in one view
    and ordered in the other counts as flipped.

    Examples:
        >>> import torch
        >>> agent = torch.tensor([[1.0, 2.0], [3.0, 0.0]])   # the same in both views
        >>> flip_rate(agent, agent)
        0.0
        >>> flip_rate(agent, agent.flip(1))                  # the order follows the cue
        1.0
    """
    if kept.shape != inverted.shape or kept.ndim != 2 or kept.shape[1] != 2:
        raise ValueError(
            f"flip_rate needs two [N, 2] returns of one set of pairs, got "
            f"{tuple(kept.shape)} and {tuple(inverted.shape)}."
        )
    order = torch.sign(kept[:, 1] - kept[:, 0])
    return float((order != torch.sign(inverted[:, 1] - inverted[:, 0])).float().mean())
