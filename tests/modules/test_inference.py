"""Tests of torchrl_pref.modules.inference (ensemble_rewards) on either kind of CPU, forced.

Its doctests run ``ensemble_rewards`` where it is; ``bf16_branch`` (tests/conftest.py)
makes ``precision="auto"`` decide as a CPU with native bf16 does (it measures, under the
caller's ``no_grad``) and as an AVX2-only one does (float32, no measurement), whatever CPU
runs the suite.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from tests._hardware import twin_in
from torchrl_pref import RewardEnsemble, ensemble_rewards
from torchrl_pref.modules import precision as precision_module
from torchrl_pref.modules.precision import RESOLVED


def steps(seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    return TensorDict(
        pixels=torch.randint(0, 256, (3, 5, 1, 36, 36), generator=gen, dtype=torch.uint8),
        action=torch.rand(3, 5, 1, generator=gen),
        batch_size=[3, 5],
    )


def test_a_fresh_auto_ensemble_scores_under_no_grad_on_either_kind_of_cpu(monkeypatch, bf16_branch):
    """A first forward of an untrained ``"auto"`` ensemble inside ``torch.no_grad()`` (what
    relabelling, the query selectors and the scores do): where bf16 is native it measures
    both precisions there (a forward + backward: it needs autograd), then scores in its
    choice; elsewhere float32. The caller's no-grad mode is left as it was."""
    native = bf16_branch == "native_bf16"
    measured = []
    real = precision_module.measure_precisions

    def counting(*args, **kwargs):
        measured.append(torch.is_grad_enabled())
        return real(*args, **kwargs)

    monkeypatch.setattr("torchrl_pref.modules.reward.measure_precisions", counting)
    torch.manual_seed(0)
    ensemble = RewardEnsemble((1, 36, 36), action_dim=1, num_members=2, feature_dim=16).eval()
    data = steps()
    with torch.no_grad():
        rewards = ensemble_rewards(ensemble, data, chunk=4)
        assert not torch.is_grad_enabled()
    chosen = ensemble.compute_precision()
    assert measured == ([True] if native else [])  # measured once, with autograd on
    assert chosen in (RESOLVED if native else ("float32",))
    twin = twin_in(ensemble, chosen)
    with torch.no_grad():
        expected = twin(data["pixels"], data["action"]).mean(-1)
    assert rewards.shape == (3, 5) and rewards.dtype == torch.float32
    torch.testing.assert_close(rewards, expected, rtol=0, atol=1e-6)
