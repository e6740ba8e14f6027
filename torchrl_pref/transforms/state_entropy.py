"""State-entropy intrinsic reward for PEBBLE's unsupervised pre-training."""

from __future__ import annotations

import torch


class StateEntropyReward:
    """Particle-based state entropy: the distance to the k-th nearest stored state.

    PEBBLE pre-trains the policy on ``r_int(s) = ||s - s^{(k)}||``, with ``s^{(k)}``
    the k-th nearest neighbour of ``s`` among the states in the replay buffer,
    normalised by a running estimate of its standard deviation (floored at 1% of its
    running mean, so equal distances do not blow up).

    Args:
        k: which neighbour (PEBBLE: 5).
        chunk: reference states compared per step (bounds the memory of the
            distance matrix).
        momentum: of the running std estimate.
        standardise: divide each state dimension by its std over the reference
            first, so a dimension on a small scale (MountainCar's velocity, 20x
            smaller than its position) counts as much as the others.

    Examples:
        >>> import torch
        >>> reward = StateEntropyReward(k=1)
        >>> states = torch.tensor([[0.0], [1.0], [10.0]])
        >>> reward(states, states, normalise=False)  # nearest other state
        tensor([1., 1., 9.])
    """

    def __init__(
        self, k: int = 5, chunk: int = 8192, momentum: float = 0.01, standardise: bool = False
    ) -> None:
        if k < 1:
            raise ValueError(f"k must be >= 1, got {k}.")
        self.k, self.chunk, self.momentum = k, chunk, momentum
        self.standardise = standardise
        self.mean: torch.Tensor | None = None
        self.std: torch.Tensor | None = None

    @torch.no_grad()
    def distances(self, states: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
        """k-th nearest-neighbour distance of each of ``states [B, D]`` in ``reference [N, D]``.

        A state that is also in ``reference`` is its own nearest neighbour at
        distance 0, so the (k + 1)-th smallest distance is taken, as PEBBLE does.
        """
        states, reference = states.flatten(1).float(), reference.flatten(1).float()
        if self.standardise and reference.shape[0] > 1:
            scale = reference.std(0).clamp_min(1e-8)
            states, reference = states / scale, reference / scale
        kth = min(self.k + 1, reference.shape[0])
        best = None
        for start in range(0, reference.shape[0], self.chunk):
            dist = torch.cdist(states, reference[start : start + self.chunk])
            best = dist if best is None else torch.cat([best, dist], dim=1)
            best = best.topk(min(kth, best.shape[1]), dim=1, largest=False).values
        if best is None:
            raise ValueError("reference holds no states to measure distances to.")
        return best[:, -1]

    def __call__(
        self, states: torch.Tensor, reference: torch.Tensor, normalise: bool = True
    ) -> torch.Tensor:
        """Intrinsic rewards ``[B]``, divided by the running std when ``normalise``."""
        reward = self.distances(states, reference)
        if not normalise:
            return reward
        batch_mean, batch_std = reward.mean(), reward.std(unbiased=False)
        if self.std is None:
            self.mean, self.std = batch_mean, batch_std
        else:
            # state_dict/load_state_dict and the branch above set mean and std together.
            assert self.mean is not None
            self.mean = self.mean.lerp(batch_mean, self.momentum)
            self.std = self.std.lerp(batch_std, self.momentum)
        # Equal distances (a grid, a stuck agent) have std 0: floor it by the mean's scale.
        scale = torch.maximum(self.std, 1e-2 * self.mean).clamp_min(1e-8)
        return reward / scale

    def state_dict(self) -> dict:
        """The running statistics, for checkpoints."""
        return {"mean": self.mean, "std": self.std}

    def load_state_dict(self, state: dict) -> None:
        self.mean, self.std = state["mean"], state["std"]
