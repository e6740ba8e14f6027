"""Tests of torchrl_pref.objectives.preference."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from tests._synthetic import labelled_square_pairs
from torchrl_pref import (
    MotionMaskAugment,
    PreferenceLoss,
    RewardEnsemble,
    RewardModel,
    RewardTrainer,
    reward_scores,
)
from torchrl_pref.modules.precision import native_bf16


class LinearMeanReward(nn.Module):
    """Tiny deterministic ensemble: member e rewards ``w_e * mean(frame) + v_e * a + b_e``."""

    def __init__(self, num_members=2, action_dim=1):
        super().__init__()
        self.action_dim = action_dim
        self.w = nn.Parameter(torch.linspace(0.5, 1.5, num_members))
        self.v = nn.Parameter(torch.linspace(-1.0, 1.0, num_members))
        self.b = nn.Parameter(torch.linspace(0.1, -0.1, num_members))

    def forward(self, frames, action=None):
        x = frames.float().div(255).mean((-1, -2, -3))[..., None]
        r = self.w * x + self.b
        if self.action_dim:
            r = r + self.v * action[..., :1]
        return r


def as_module(model, pixels="pixels", action="action"):
    """The tiny ensemble as the TensorDictModule the loss reads."""
    return TensorDictModule(model, in_keys=[pixels, action], out_keys=["member_rewards"])


def make_pairs(batch=3, steps=4, size=16, seed=0):
    gen = torch.Generator().manual_seed(seed)
    pixels = torch.randint(0, 256, (batch, 2, steps, 3, size, size), generator=gen)
    pixels[..., : size // 2] = pixels[:, :, :1, :, :, : size // 2]  # static left half
    return TensorDict(
        segments=TensorDict(
            pixels=pixels.to(torch.uint8),
            action=torch.rand(batch, 2, steps, 1, generator=gen),
            batch_size=[batch, 2, steps],
        ),
        label=torch.tensor([0.0, 1.0, 0.5, 0.7, 0.2][:batch]),
        batch_size=[batch],
    )


def hand_loss(model, pairs, augment=None, lambda_ce=1.0, lambda_inv=0.6, detach_orig=False):
    """Pair by pair, member by member, with explicit loops."""
    seg = pairs["segments"]
    copies = None
    if augment is not None:
        copies = augment(seg.select("pixels").clone())["pixels_aug"]  # [B, 2, T, K, ...]
    batch = pairs.batch_size[0]
    members = model.w.numel()
    total_ce, total_inv = 0.0, 0.0
    for e in range(members):
        ce_e, inv_e, n_ce, n_inv = 0.0, 0.0, 0, 0
        for i in range(batch):
            y = float(pairs["label"][i])
            r = [model(seg["pixels"][i, j], seg["action"][i, j])[:, e] for j in range(2)]
            variants = [r]
            if copies is not None:
                for k in range(copies.shape[3]):
                    variants.append(
                        [model(copies[i, j, :, k], seg["action"][i, j])[:, e] for j in range(2)]
                    )
            for rv in variants:
                r0, r1 = rv[0].sum(), rv[1].sum()
                p1 = torch.exp(r1) / (torch.exp(r0) + torch.exp(r1))
                ce_e = ce_e - (y * torch.log(p1) + (1 - y) * torch.log(1 - p1))
                n_ce += 1
            if copies is not None:
                for j in range(2):
                    orig = r[j].detach() if detach_orig else r[j]
                    norms = [torch.linalg.norm(orig - v[j]) for v in variants[1:]]
                    inv_e = inv_e + sum(norms) / len(norms)
                    n_inv += 1
        total_ce = total_ce + ce_e / n_ce
        if n_inv:
            total_inv = total_inv + inv_e / n_inv
    return lambda_ce * total_ce, lambda_inv * total_inv


class TestPreferenceLoss:
    def test_pebble_matches_hand_computation(self):
        model, pairs = LinearMeanReward(), make_pairs()
        out = PreferenceLoss(as_module(model))(pairs)
        ce, _ = hand_loss(model, pairs)
        assert torch.allclose(out["loss_ce"], ce, atol=1e-5)
        assert out["loss_inv"] == 0
        assert "accuracy_aug" not in out

    def test_augmented_matches_hand_computation(self):
        model, pairs = LinearMeanReward(), make_pairs()
        augment = MotionMaskAugment(sigmas=(1.0, 2.0))
        out = PreferenceLoss(as_module(model), augment=augment)(pairs)
        ce, inv = hand_loss(model, pairs, augment)
        assert torch.allclose(out["loss_ce"], ce, atol=1e-5)
        assert torch.allclose(out["loss_inv"], inv, atol=1e-5)
        assert out["loss_inv"] > 0
        assert out["accuracy_aug_member"].shape == (2,)

    def test_lambda_inv_zero_keeps_augmented_pairs(self):
        model, pairs = LinearMeanReward(), make_pairs()
        augment = MotionMaskAugment(sigmas=(1.0, 2.0))
        out = PreferenceLoss(as_module(model), augment=augment, lambda_inv=0.0)(pairs)
        ce, _ = hand_loss(model, pairs, augment)
        plain = PreferenceLoss(as_module(model))(pairs)
        assert out["loss_inv"] == 0
        assert torch.allclose(out["loss_ce"], ce, atol=1e-5)
        assert not torch.allclose(out["loss_ce"], plain["loss_ce"])

    def test_lambdas_scale(self):
        model, pairs = LinearMeanReward(), make_pairs()
        augment = MotionMaskAugment(sigmas=(1.0,))
        base = PreferenceLoss(as_module(model), augment=augment, lambda_ce=1.0, lambda_inv=1.0)(
            pairs
        )
        scaled = PreferenceLoss(as_module(model), augment=augment, lambda_ce=2.0, lambda_inv=0.5)(
            pairs
        )
        assert torch.allclose(scaled["loss_ce"], 2 * base["loss_ce"])
        assert torch.allclose(scaled["loss_inv"], 0.5 * base["loss_inv"])

    @pytest.mark.parametrize("through_original", [True, False])
    def test_invariance_gradient_option(self, through_original):
        pairs = make_pairs()
        augment = MotionMaskAugment(sigmas=(1.0,))
        model = LinearMeanReward()
        loss = PreferenceLoss(
            as_module(model), augment=augment, inv_grad_through_original=through_original
        )
        loss(pairs)["loss_inv"].backward()
        grad = model.w.grad.clone()
        reference = LinearMeanReward()
        _, inv = hand_loss(reference, pairs, augment, detach_orig=not through_original)
        inv.backward()
        assert torch.allclose(grad, reference.w.grad, atol=1e-5)

    def test_gradients_reach_every_member(self):
        ens = RewardEnsemble((3, 48, 48), action_dim=1, num_members=3)
        pairs = labelled_square_pairs(4, steps=3, size=48)
        pairs["segments", "action"] = torch.zeros(4, 2, 3, 1)
        out = PreferenceLoss(ens, augment=MotionMaskAugment(sigmas=(1.0,)))(pairs)
        (out["loss_ce"] + out["loss_inv"]).backward()
        for member in ens.members:
            assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in member.parameters())

    def test_set_keys_and_in_keys(self):
        model, pairs = LinearMeanReward(), make_pairs()
        renamed = TensorDict(
            pair=pairs["segments"].rename_key_("pixels", "obs").rename_key_("action", "act"),
            pref=pairs["label"],
            batch_size=pairs.batch_size,
        )
        loss = PreferenceLoss(as_module(model, pixels="obs", action="act"))
        loss.set_keys(segments="pair", label="pref")
        assert loss.in_keys == [("pair", "obs"), ("pair", "act"), "pref"]
        assert list(loss.out_keys) == ["loss_ce", "loss_inv"]
        assert torch.allclose(
            loss(renamed)["loss_ce"], PreferenceLoss(as_module(model))(make_pairs())["loss_ce"]
        )
        with pytest.raises(ValueError, match="not an accepted"):
            loss.set_keys(pixel="x")

    def test_reward_model_face_with_nested_keys(self):
        ensemble = RewardEnsemble((3, 16, 16), num_members=2, encoder="drq", feature_dim=8)
        pairs = labelled_square_pairs(3, steps=4, size=16)
        assert PreferenceLoss(ensemble).in_keys == [("segments", "pixels"), "label"]
        plain = PreferenceLoss(ensemble)(pairs)["loss_ce"]
        via_model = PreferenceLoss(RewardModel(ensemble))(pairs)["loss_ce"]
        assert torch.allclose(plain, via_model)

    def test_reductions(self):
        model, pairs = LinearMeanReward(), make_pairs(batch=4)
        augment = MotionMaskAugment(sigmas=(1.0, 2.0))
        mean = PreferenceLoss(as_module(model), augment=augment)(pairs)
        total = PreferenceLoss(as_module(model), augment=augment, reduction="sum")(pairs)
        none = PreferenceLoss(as_module(model), augment=augment, reduction="none")(pairs)
        assert none["loss_ce"].shape == (4, 3, 2)  # pairs, 1 + K, members
        assert none["loss_inv"].shape == (4, 2, 2)  # pairs, segments, members
        assert torch.allclose(total["loss_ce"], none["loss_ce"].sum())
        assert torch.allclose(mean["loss_ce"], none["loss_ce"].mean((0, 1)).sum())
        assert torch.allclose(mean["loss_inv"], none["loss_inv"].mean((0, 1)).sum())

    @pytest.mark.parametrize("augmented", [False, True])
    def test_one_batch_per_member(self, augmented):
        """Pairs [E, B]: member e's loss is its loss on its own batch e, alone."""
        model = LinearMeanReward()
        augment = MotionMaskAugment(sigmas=(1.0,)) if augmented else None
        first, second = make_pairs(batch=3, seed=0), make_pairs(batch=3, seed=1)
        loss = PreferenceLoss(as_module(model), augment=augment, reduction="none")
        each = loss(torch.stack([first, second]))
        alone = [loss(first), loss(second)]
        for member in range(2):
            expected = alone[member]["loss_ce"][..., member]
            assert torch.allclose(each["loss_ce"][member], expected, atol=1e-6)
            if augmented:
                assert torch.allclose(
                    each["loss_inv"][member], alone[member]["loss_inv"][..., member], atol=1e-6
                )
        mean = PreferenceLoss(as_module(model), augment=augment)(torch.stack([first, second]))
        expected = sum(alone[m]["loss_ce"][..., m].mean() for m in range(2))
        assert torch.allclose(mean["loss_ce"], expected, atol=1e-6)

    def test_one_batch_per_member_on_the_ensemble_matches_the_generic_path(self):
        torch.manual_seed(0)
        ensemble = RewardEnsemble(
            (3, 16, 16), num_members=2, encoder="drq", feature_dim=8, precision="float32"
        )
        pairs = torch.stack([labelled_square_pairs(3, steps=4, size=16, seed=s) for s in (0, 1)])
        augment = MotionMaskAugment(sigmas=(1.0,))
        fast = PreferenceLoss(ensemble, augment=augment)(pairs)
        generic = PreferenceLoss(
            TensorDictModule(ensemble, in_keys=["pixels"], out_keys=["member_rewards"]),
            augment=augment,
        )(pairs)
        assert torch.allclose(fast["loss_ce"], generic["loss_ce"], atol=1e-5)
        assert torch.allclose(fast["loss_inv"], generic["loss_inv"], atol=1e-5)
        with pytest.raises(ValueError, match=r"\[E=2, B\]"):
            PreferenceLoss(ensemble)(torch.stack([pairs[0]] * 3))

    def test_accuracy_ignores_equal_labels(self):
        model = LinearMeanReward()
        pairs = make_pairs(batch=3)
        out = PreferenceLoss(as_module(model))(pairs)
        returns = torch.stack(
            [
                model(pairs["segments", "pixels"][:, j], pairs["segments", "action"][:, j]).sum(1)
                for j in range(2)
            ],
            1,
        )
        correct = ((returns[:, 1] > returns[:, 0]).float() == pairs["label"][:, None]).float()
        assert torch.allclose(out["accuracy_member"], correct[:2].mean(0))  # label 0.5 left out

    def test_state_dict(self):
        ens = RewardEnsemble((3, 48, 48))
        loss = PreferenceLoss(ens)
        other = PreferenceLoss(RewardEnsemble((3, 48, 48)))
        other.load_state_dict(loss.state_dict())
        assert all(
            torch.equal(a, b)
            for a, b in zip(ens.parameters(), other.reward_model.parameters(), strict=True)
        )

    @pytest.mark.parametrize(
        "mutate, error, match",
        [
            (lambda td: td.exclude("label"), KeyError, "label"),
            (lambda td: td.set("label", torch.tensor([0.0, 2.0, 0.5])), ValueError, r"\[0, 1\]"),
            (
                lambda td: td.set("label", torch.tensor([0.0, float("nan"), 0.5])),
                ValueError,
                r"finite .*pairs at \[\[1\]\]",
            ),
            (lambda td: td.set("label", torch.rand(3, 2)), ValueError, "'label' must have shape"),
            (lambda td: td[:0], ValueError, "no steps or no pairs"),
            (lambda td: td.set("segments", td["segments"][:, :, :0]), ValueError, "no steps"),
            (
                lambda td: td.set("segments", torch.stack([td["segments"]] * 3, 1)[:, :, 0]),
                ValueError,
                r"\[\*B, 2, T\]",
            ),
            (lambda td: td.exclude("segments"), KeyError, "segments"),
            (lambda td: td.exclude(("segments", "action")), KeyError, "action"),
        ],
    )
    def test_bad_input(self, mutate, error, match):
        with pytest.raises(error, match=match):
            PreferenceLoss(as_module(LinearMeanReward()))(mutate(make_pairs()))

    def test_bad_options(self):
        with pytest.raises(ValueError, match="reduction"):
            PreferenceLoss(as_module(LinearMeanReward()), reduction="max")
        with pytest.raises(ValueError, match="lambda"):
            PreferenceLoss(as_module(LinearMeanReward()), lambda_inv=-1)
        for bad in (float("nan"), float("inf")):
            with pytest.raises(ValueError, match="lambda_inv must be finite"):
                PreferenceLoss(as_module(LinearMeanReward()), lambda_inv=bad)
            with pytest.raises(ValueError, match="lambda_ce must be finite"):
                PreferenceLoss(as_module(LinearMeanReward()), lambda_ce=bad)
        with pytest.raises(TypeError, match="lambda_inv must be a number, got str"):
            PreferenceLoss(as_module(LinearMeanReward()), lambda_inv="abc")
        with pytest.raises(ValueError, match="time_dim"):
            PreferenceLoss(as_module(LinearMeanReward()), augment=MotionMaskAugment(time_dim=None))


EMULATED_BF16 = pytest.mark.skipif(
    not native_bf16("cpu"),
    reason="this CPU emulates bf16 (5-20x slower than float32); tested where it is native",
)


@pytest.mark.parametrize(
    "precision, augmented",
    [
        pytest.param("bfloat16", False, marks=EMULATED_BF16),
        ("float32", False),
        # with the augmentation: three copies of every frame, 12 epochs (~3 min on 2 AVX2
        # cores, the suite's longest); the recipe's tiny runs train with it in every run
        pytest.param("bfloat16", True, marks=[EMULATED_BF16, pytest.mark.slow]),
        pytest.param("float32", True, marks=pytest.mark.slow),
    ],
)
def test_learns_object_position_reward(precision, augmented):
    """<= 200 labelled pairs of a square over a textured background -> >= 90% held out,
    through the recipe's path: ``RewardTrainer`` (B-Pref's epochs and stop rule) and the
    package's held-out ``reward_scores`` (measured here, float32: 0.935 with and without
    the augmentation, 10 and 12 epochs)."""
    train_pairs = labelled_square_pairs(200, seed=0)
    test_pairs = labelled_square_pairs(200, seed=1)
    torch.manual_seed(0)
    ensemble = RewardEnsemble((3, 64, 64), action_dim=0, num_members=3, precision=precision)
    before = reward_scores(ensemble, test_pairs)["accuracy"]
    augment = MotionMaskAugment() if augmented else None
    trainer = RewardTrainer(
        PreferenceLoss(ensemble, augment=augment),
        torch.optim.Adam(ensemble.parameters(), lr=1e-3),
        batch_pairs=32,
        max_epochs=12,
        stop_accuracy=0.97,
        seed=0,
    )
    trainer.train(train_pairs)
    after = reward_scores(ensemble, test_pairs)["accuracy"]
    assert after >= 0.9, f"held-out accuracy {after:.3f} (before training {before:.3f})"
    assert math.isfinite(before)
