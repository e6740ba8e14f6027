"""Tests of torchrl_pref.feedback.relabel, and the TorchRL behaviour it works around."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from tests._synthetic import collected_steps as steps
from torchrl_pref import RewardEnsemble, TrajectoryStore, ensemble_rewards, relabel
from torchrl_pref.data.steps import segment_steps, transitions  # the recipe's contract
from torchrl_pref.modules.precision import RESOLVED


@pytest.fixture
def wrapped():
    """150 steps into 100 slots of both the SAC buffer and the store: 50 overwritten."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100), batch_size=8)
    store = TrajectoryStore(capacity=100)
    data = steps(150)
    for part in (slice(0, 80), slice(80, 150)):
        rb.extend(transitions(data[part]))
        store.extend(segment_steps(data[part], first_step=part.start))
    ensemble = RewardEnsemble(
        (1, 16, 16), action_dim=1, num_members=2, encoder="drq", feature_dim=8
    )
    return rb, store, ensemble, data


def test_relabel_writes_each_slot_from_its_own_frame_after_the_wrap(wrapped):
    rb, store, ensemble, data = wrapped
    before = rb[:]
    seconds, stats = relabel(rb, store, ensemble)
    after = rb[:]
    assert len(rb) == 100 and seconds >= 0 and stats is None
    assert torch.equal(before["observation"], after["observation"])  # only rewards change
    order = torch.cat([torch.arange(100, 150), torch.arange(50, 100)])  # slot -> step
    assert torch.equal(after["observation"].squeeze(-1), order.float())
    expected = ensemble_rewards(ensemble, data[order])
    assert torch.allclose(after["next", "reward"].squeeze(-1), expected)


def test_normalised_relabel_returns_the_stats_new_steps_share(wrapped):
    rb, store, ensemble, data = wrapped
    _, stats = relabel(rb, store, ensemble, normalise=True)
    raw = ensemble_rewards(ensemble, store.storage, index=torch.arange(100))
    assert stats == pytest.approx((raw.mean().item(), raw.std().item()), rel=1e-4)
    assert torch.allclose(rb[:]["next", "reward"].squeeze(-1), (raw - stats[0]) / stats[1])
    fresh = ensemble_rewards(ensemble, data[:5], stats=stats)
    assert torch.allclose(fresh, (ensemble_rewards(ensemble, data[:5]) - stats[0]) / stats[1])


@pytest.mark.parametrize("normalise", [False, True])
def test_nonpositive_relabel_makes_every_step_cost_and_keeps_the_ranking(wrapped, normalise):
    rb, store, ensemble, _ = wrapped
    raw = ensemble_rewards(ensemble, store.storage, index=torch.arange(100))
    _, (offset, scale) = relabel(rb, store, ensemble, normalise=normalise, nonpositive=True)
    written = rb[:]["next", "reward"].squeeze(-1)
    assert offset == pytest.approx(raw.max().item())
    assert scale == (pytest.approx(raw.std().item(), rel=1e-4) if normalise else 1.0)
    assert written.max().item() == pytest.approx(0.0, abs=1e-6) and (written <= 1e-6).all()
    assert torch.equal(written.argsort(), raw.argsort())  # a shift (and scale): same order


def test_a_store_ahead_of_the_buffer_is_refused(wrapped):
    rb, store, ensemble, data = wrapped
    store.extend(data[:3])
    with pytest.raises(RuntimeError, match="out of step"):
        relabel(rb, store, ensemble)


def test_relabel_under_no_grad_with_a_fresh_auto_ensemble_on_either_kind_of_cpu(
    wrapped, bf16_branch
):
    """The recipe's first relabelling can meet an ensemble no training resolved (a resumed
    run's, a loaded one): ``auto`` then decides inside relabel's no-grad inference, by
    measuring where bf16 is native (forced here on any CPU), float32 elsewhere; the
    rewards written are those of the precision it chose."""
    from tests._hardware import twin_in

    rb, store, ensemble, data = wrapped
    with torch.no_grad():
        _, stats = relabel(rb, store, ensemble, normalise=True)
    chosen = ensemble.compute_precision()
    assert chosen in (("float32",) if bf16_branch == "no_native_bf16" else RESOLVED)
    order = torch.cat([torch.arange(100, 150), torch.arange(50, 100)])  # slot -> step
    expected = (ensemble_rewards(twin_in(ensemble, chosen), data[order]) - stats[0]) / stats[1]
    torch.testing.assert_close(rb[:]["next", "reward"].squeeze(-1), expected, rtol=0, atol=1e-5)


@pytest.mark.xfail(
    strict=True,
    reason="torchrl 0.15: Storage.set on slots already written grows len (relabel writes "
    "through the storage's view instead); when this passes, relabel can use Storage.set",
)
def test_torchrl_storage_set_on_written_slots_keeps_len():
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
    rb.extend(TensorDict({("next", "reward"): torch.zeros(30, 1)}, [30]))
    rb.storage.set(torch.arange(30), TensorDict({("next", "reward"): torch.ones(30, 1)}, [30]))
    assert len(rb) == 30


@pytest.mark.parametrize("normalise", [False, True])
def test_a_diverged_model_relabels_nothing_and_says_how_many(wrapped, normalise):
    """Measured before: a NaN weight relabelled every slot of the SAC buffer NaN (and with
    normalise returned NaN stats for the new steps), without an error."""
    rb, store, ensemble, _ = wrapped
    before = rb[:]["next", "reward"].clone()
    with torch.no_grad():
        next(ensemble.parameters()).fill_(float("nan"))
    with pytest.raises(ValueError, match=r"100 of 100 relabelled rewards are not finite"):
        relabel(rb, store, ensemble, normalise=normalise)
    assert torch.equal(rb[:]["next", "reward"], before)  # nothing written
