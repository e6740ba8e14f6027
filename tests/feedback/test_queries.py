"""Tests of torchrl_pref.feedback.queries: each selector picks what it claims."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from torchrl_pref import (
    DisagreementSelector,
    EntropySelector,
    KCenterDisagreementSelector,
    KCenterEntropySelector,
    KCenterSelector,
    RewardEnsemble,
    UniformSelector,
    make_selector,
)
from torchrl_pref.feedback import member_preference_probs, pair_features
from torchrl_pref.feedback.queries import SELECTORS, k_center_greedy


def clustered(n_per=10, centers=((0, 0), (10, 0), (0, 10), (10, 10)), seed=0):
    gen = torch.Generator().manual_seed(seed)
    points = [torch.tensor(c).float() + 0.1 * torch.randn(n_per, 2, generator=gen) for c in centers]
    return torch.cat(points)  # cluster i holds rows [i * n_per, (i + 1) * n_per)


def test_uniform_distinct_and_seeded():
    cands = TensorDict(batch_size=[50])
    picks = UniformSelector(seed=0).select(cands, 20)
    assert picks.unique().numel() == 20 and (picks < 50).all()
    assert torch.equal(picks, UniformSelector(seed=0).select(cands, 20))
    assert UniformSelector().num_candidates(5) == 5


def test_disagreement_picks_largest_std():
    probs = torch.tensor([[0.5, 0.5], [0.1, 0.9], [0.4, 0.6], [0.0, 1.0], [0.9, 0.9]])
    picks = DisagreementSelector().select(TensorDict(member_probs=probs, batch_size=[5]), 2)
    assert set(picks.tolist()) == {1, 3}
    assert DisagreementSelector(large_batch=10).num_candidates(5) == 50


def test_entropy_picks_most_uncertain():
    probs = torch.tensor([[0.99, 0.98], [0.5, 0.5], [0.1, 0.05], [0.45, 0.6]])
    picks = EntropySelector().select(TensorDict(member_probs=probs, batch_size=[4]), 2)
    assert set(picks.tolist()) == {1, 3}


def test_kcenter_covers_clusters():
    features = clustered()
    picks = KCenterSelector().select(TensorDict(features=features, batch_size=[40]), 4)
    assert sorted((picks // 10).tolist()) == [0, 1, 2, 3]  # one per cluster


def test_kcenter_avoids_labelled_regions():
    features = clustered()
    labelled = TensorDict(features=clustered(n_per=3)[:6], batch_size=[6])  # clusters 0 and 1
    picks = KCenterSelector().select(TensorDict(features=features, batch_size=[40]), 2, labelled)
    assert sorted((picks // 10).tolist()) == [2, 3]


def test_k_center_greedy_is_vectorised_and_distinct():
    features = torch.randn(2000, 8)
    picks = k_center_greedy(features, 100)
    assert picks.unique().numel() == 100


@pytest.mark.parametrize("cls", [KCenterDisagreementSelector, KCenterEntropySelector])
def test_kcenter_after_score(cls):
    features = clustered()
    probs = torch.full((40, 2), 0.99)
    informative = torch.tensor([0, 1, 2, 3, 10, 11, 20, 21, 22, 23, 30, 31])  # in every cluster...
    probs[informative] = torch.tensor([0.3, 0.7])  # ...disagree and are uncertain
    probs[12:20] = torch.tensor([0.45, 0.55])  # cluster 1 holds more uncertain pairs
    cands = TensorDict(features=features, member_probs=probs, batch_size=[40])
    picks = cls().select(cands, 4)
    assert sorted((picks // 10).tolist()) == [0, 1, 2, 3]  # spread over clusters...
    scored = set(informative.tolist()) | set(range(12, 20))  # 20 of 40; the rest score lowest
    assert set(picks.tolist()) <= scored  # ...among the better-scored half


def test_member_preference_probs_and_features():
    ens = RewardEnsemble((3, 48, 48), action_dim=1, num_members=2, precision="float32")
    gen = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (5, 2, 3, 3, 48, 48), generator=gen, dtype=torch.uint8)
    action = torch.rand(5, 2, 3, 1, generator=gen)
    obs = torch.rand(5, 2, 3, 4, generator=gen)
    pairs = TensorDict(
        segments=TensorDict(pixels=pixels, action=action, observation=obs, batch_size=[5, 2, 3]),
        batch_size=[5],
    )
    probs = member_preference_probs(ens, pairs, chunk=3)
    with torch.no_grad():
        returns = ens(pixels, action).sum(2)
    assert probs.shape == (5, 2)
    assert torch.allclose(probs, torch.sigmoid(returns[:, 1] - returns[:, 0]), atol=1e-5)
    assert pair_features(pairs).shape == (5, 2 * 3 * 4)


def test_make_selector_and_errors():
    assert isinstance(make_selector("kcenter_entropy", large_batch=5), KCenterEntropySelector)
    with pytest.raises(ValueError, match="Unknown query selector"):
        make_selector("greedy")
    with pytest.raises(KeyError, match="member_probs"):
        DisagreementSelector().select(TensorDict(batch_size=[3]), 1)
    with pytest.raises(KeyError, match="features"):
        KCenterSelector().select(TensorDict(batch_size=[3]), 1)
    with pytest.raises(ValueError, match="large_batch"):
        EntropySelector(large_batch=0)


@pytest.mark.parametrize("name", sorted(SELECTORS))
def test_selectors_need_only_what_they_declare(name):
    """Callers compute only the entries a selector declares it reads."""
    selector = make_selector(name)
    candidates = TensorDict(batch_size=[40])
    if selector.reads_probs:
        candidates["member_probs"] = torch.rand(40, 3)
    if selector.reads_features:
        candidates["features"] = clustered()
    picks = selector.select(candidates, 4)
    assert picks.unique().numel() == 4
    assert selector.informed == (name != "uniform")
