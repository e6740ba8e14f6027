"""Helpers of the tests that force the machine's branches (docs/hardware_branches.md).

The branches of ``precision="auto"`` are forced by the ``bf16_branch`` fixture
(tests/conftest.py).
"""

from __future__ import annotations

from torchrl_pref import RewardEnsemble


def twin_in(ensemble: RewardEnsemble, precision: str) -> RewardEnsemble:
    """The same weights, on the same device, built to run in ``precision``
    (``"float32"`` or ``"bfloat16"``): what ``ensemble`` gives once ``"auto"`` chose it."""
    twin = RewardEnsemble(**{**ensemble.config(), "precision": precision})
    twin.load_state_dict(ensemble.state_dict())
    return twin.to(next(ensemble.parameters()).device).eval()
