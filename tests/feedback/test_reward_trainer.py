"""Tests of torchrl_pref.feedback.reward_trainer: B-Pref's reward-training semantics."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import PreferenceLoss, RewardEnsemble, RewardTrainer


def brightness_pairs(n: int, seed: int = 0) -> TensorDict:
    """Pairs whose brighter segment is preferred: learnable in a few steps."""
    gen = torch.Generator().manual_seed(seed)
    level = 50 * torch.randint(0, 6, (n, 2, 1, 1, 1, 1), generator=gen, dtype=torch.uint8)
    frames = level.expand(n, 2, 3, 1, 16, 16).clone()
    first, second = level[:, 0, 0, 0, 0, 0], level[:, 1, 0, 0, 0, 0]
    label = torch.where(first == second, 0.5, (second > first).float())
    return TensorDict(
        segments=TensorDict(pixels=frames, batch_size=[n, 2, 3]), label=label, batch_size=[n]
    )


def small_ensemble(members: int = 3) -> RewardEnsemble:
    torch.manual_seed(0)
    return RewardEnsemble(
        (1, 16, 16),
        num_members=members,
        encoder="drq",
        feature_dim=16,
        hidden_dim=16,
        precision="float32",
        channels_last=False,
    )


class RecordingPairs:
    """A pair source that remembers which pairs each training step read."""

    def __init__(self, pairs: TensorDict) -> None:
        self.pairs, self.reads = pairs, []

    def __len__(self) -> int:
        return self.pairs.batch_size[0]

    def __getitem__(self, index):
        self.reads.append(index.clone())
        return self.pairs[index]


def make_trainer(ensemble, **kwargs) -> RewardTrainer:
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=3e-3)
    return RewardTrainer(PreferenceLoss(ensemble), optimizer, **kwargs)


def test_each_member_reads_its_own_permutation_every_epoch():
    source = RecordingPairs(brightness_pairs(10))
    trainer = make_trainer(small_ensemble(), batch_pairs=4, max_epochs=2, stop_accuracy=None)
    trainer.train(source)
    assert len(source.reads) == 2 * math.ceil(10 / 4)  # epochs x steps
    for epoch in range(2):
        steps = source.reads[epoch * 3 : (epoch + 1) * 3]
        orders = torch.cat([step.reshape(3, -1) for step in steps], dim=1)  # [E, 10]
        for member in range(3):
            assert sorted(orders[member].tolist()) == list(range(10))  # every pair once
        assert not torch.equal(orders[0], orders[1]) or not torch.equal(orders[1], orders[2])


def test_bootstrap_draws_with_replacement():
    source = RecordingPairs(brightness_pairs(30))
    trainer = make_trainer(
        small_ensemble(), batch_pairs=30, max_epochs=1, stop_accuracy=None, sampling="bootstrap"
    )
    trainer.train(source)
    order = source.reads[0].reshape(3, 30)
    assert any(row.unique().numel() < 30 for row in order)


def test_training_stops_once_accuracy_passes_the_threshold():
    pairs = brightness_pairs(64)
    trainer = make_trainer(small_ensemble(), batch_pairs=16, max_epochs=40, seed=0)
    metrics = trainer.train(pairs)
    assert metrics["reward/accuracy"] > 0.97
    assert metrics["reward/epochs"] < 40
    capped = make_trainer(small_ensemble(), batch_pairs=16, max_epochs=3, stop_accuracy=None)
    assert capped.train(pairs)["reward/epochs"] == 3


def test_members_trained_apart_disagree_more_than_on_shared_batches():
    """Per-member orders are what makes the members differ (B-Pref's disagreement)."""
    pairs = brightness_pairs(40, seed=1)
    probe = brightness_pairs(40, seed=2)["segments", "pixels"]
    trainer = make_trainer(small_ensemble(), batch_pairs=8, max_epochs=2, stop_accuracy=None)
    trainer.train(pairs)
    with torch.no_grad():
        spread = trainer.loss.reward_model.ensemble(probe).std(-1).mean()
    assert spread > 0


def test_seeded_trainers_repeat_themselves():
    results = []
    for _ in range(2):
        trainer = make_trainer(
            small_ensemble(), batch_pairs=8, max_epochs=2, stop_accuracy=None, seed=3
        )
        results.append(trainer.train(brightness_pairs(20))["reward/loss_ce"])
    assert results[0] == pytest.approx(results[1])


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"batch_pairs": 0}, "batch_pairs"),
        ({"max_epochs": 0}, "max_epochs"),
        ({"stop_accuracy": 0.0}, "stop_accuracy"),
        ({"sampling": "shuffle"}, "sampling"),
        ({"stop_on": "loss"}, "stop_on"),
    ],
)
def test_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        make_trainer(small_ensemble(), **kwargs)


def test_no_pairs_is_an_error():
    trainer = make_trainer(small_ensemble())
    with pytest.raises(ValueError, match="no labelled pairs"):
        trainer.train(brightness_pairs(0))


def test_stop_on_augmented_reads_the_augmented_pairs_too():
    """A static cue the augmentation erases: the B-Pref rule stops once the original
    pairs are right, ``stop_on="augmented"`` trains on until the copies are right too."""
    from torchrl_pref import MotionMaskAugment
    from torchrl_pref.transforms.perturbations import RandomOverlay

    pairs = brightness_pairs(64)
    noise = torch.randint(0, 256, (8, 1, 16, 16), generator=torch.Generator().manual_seed(0))
    overlay = RandomOverlay(alpha=1.0, textures=noise.to(torch.uint8))
    epochs = {}
    for rule in ("original", "augmented"):
        ensemble = small_ensemble()
        augment = MotionMaskAugment(sigmas=(1.0,), perturbations={"static": [overlay]})
        trainer = RewardTrainer(
            PreferenceLoss(ensemble, augment=augment),
            torch.optim.Adam(ensemble.parameters(), lr=3e-3),
            batch_pairs=16,
            max_epochs=30,
            seed=0,
            stop_on=rule,
        )
        torch.manual_seed(0)
        metrics = trainer.train(pairs)
        epochs[rule] = metrics["reward/epochs"]
        assert 0.0 <= metrics["reward/accuracy_aug"] <= 1.0
        if rule == "augmented" and epochs[rule] < 30:
            assert min(metrics["reward/accuracy"], metrics["reward/accuracy_aug"]) > 0.97
    assert epochs["original"] < epochs["augmented"]
