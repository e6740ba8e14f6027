"""Query selection: which candidate pairs to ask the teacher about (PEBBLE / B-Pref schemes).

Every selector has one method, ``select(candidates, k, labelled=None) -> indices``,
and says how many candidates it wants drawn for ``k`` queries
(``num_candidates(k)``: ``k * large_batch`` for the informed ones, B-Pref's
oversampling). Candidates are a tensordict ``[N]`` carrying what the selector
reads:

* ``member_probs [N, E]``: each ensemble member's probability that segment 1
  is preferred (:func:`member_preference_probs` computes it);
* ``features [N, D]``: a vector per pair for the k-center distance (B-Pref
  concatenates the states of both segments; :func:`pair_features`).
"""

from __future__ import annotations

import abc

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey

from torchrl_pref.modules.inference import ensemble_rewards
from torchrl_pref.modules.reward import RewardEnsemble


@torch.no_grad()
def member_preference_probs(
    reward_model: RewardEnsemble,
    pairs: TensorDictBase,
    segments_key: NestedKey = "segments",
    pixels_key: NestedKey | None = None,
    action_key: NestedKey = "action",
    chunk: int = 1024,
) -> torch.Tensor:
    """``P[segment 1 preferred]`` per member, ``[N, E]``, from the summed learned rewards.

    The frames are scored ``chunk`` at a time by :func:`~torchrl_pref.ensemble_rewards`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> ensemble = RewardEnsemble((1, 36, 36), num_members=3)
        >>> frames = torch.zeros(4, 2, 5, 1, 36, 36, dtype=torch.uint8)
        >>> pairs = TensorDict(segments=TensorDict(pixels=frames, batch_size=[4, 2, 5]),
        ...                    batch_size=[4])
        >>> probs = member_preference_probs(ensemble, pairs)
        >>> probs.shape, torch.allclose(probs, torch.full_like(probs, 0.5))  # equal segments
        (torch.Size([4, 3]), True)
    """
    segments = pairs.get(segments_key)
    rewards = ensemble_rewards(
        reward_model, segments, pixels_key, action_key, chunk=chunk, reduce="none"
    )
    returns = rewards.sum(2)  # [N, 2, E]
    return torch.sigmoid(returns[:, 1] - returns[:, 0])


def pair_features(
    pairs: TensorDictBase, key: NestedKey = ("segments", "observation")
) -> torch.Tensor:
    """Both segments' entries under ``key`` flattened into one vector per pair, ``[N, D]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> states = torch.arange(24.0).reshape(3, 2, 2, 2)  # [N, 2 segments, T, state]
        >>> pairs = TensorDict(segments=TensorDict(observation=states, batch_size=[3, 2, 2]),
        ...                    batch_size=[3])
        >>> pair_features(pairs).shape
        torch.Size([3, 8])
    """
    return pairs.get(key).reshape(pairs.batch_size[0], -1).float()


def _top_k(scores: torch.Tensor, k: int) -> torch.Tensor:
    return torch.topk(scores, min(k, scores.numel())).indices


def k_center_greedy(
    features: torch.Tensor, k: int, centers: torch.Tensor | None = None
) -> torch.Tensor:
    """Greedy k-center: repeatedly pick the candidate farthest from every chosen point.

    Args:
        features: candidates ``[N, D]``.
        k: how many to pick.
        centers: points already covered ``[M, D]`` (e.g. labelled pairs); without
            them the first pick is the candidate farthest from the mean.

    Returns:
        ``k`` distinct indices into ``features``, in pick order.
    """
    n = features.shape[0]
    k = min(k, n)
    if centers is not None and centers.shape[0] > 0:
        nearest = torch.cdist(features, centers.to(features)).min(1).values
    else:
        nearest = (features - features.mean(0)).norm(dim=1)
    picked = torch.empty(k, dtype=torch.long)
    for i in range(k):
        j = int(torch.argmax(nearest))
        picked[i] = j
        nearest = torch.minimum(nearest, (features - features[j]).norm(dim=1))
        nearest[picked[: i + 1]] = -1.0
    return picked


class QuerySelector(abc.ABC):
    """Chooses ``k`` of the candidate pairs.

    Subclasses implement :meth:`select` and say what they read (``reads_probs``,
    ``reads_features``), so a round computes only that.

    Args:
        large_batch: candidates drawn per query for informed selectors (B-Pref: 10).
        probs_key: candidates' per-member preference probabilities ``[N, E]``.
        features_key: candidates' k-center features ``[N, D]``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> class MostConfident(QuerySelector):  # the pairs the ensemble is surest about
        ...     reads_probs = True
        ...     def select(self, candidates, k, labelled=None):
        ...         confidence = (self._probs(candidates).mean(-1) - 0.5).abs()
        ...         return confidence.topk(k).indices
        >>> probs = torch.tensor([[0.5, 0.5], [0.9, 0.95], [0.4, 0.45]])
        >>> selector = MostConfident(large_batch=3)
        >>> selector.num_candidates(2), selector.select(TensorDict(member_probs=probs,
        ...                                                        batch_size=[3]), 1).tolist()
        (6, [1])
    """

    #: Whether :meth:`select` reads ``probs_key`` / ``features_key``: callers compute
    #: only what the selector reads (the probabilities cost a forward of every candidate).
    reads_probs = False
    reads_features = False

    def __init__(
        self,
        large_batch: int = 10,
        probs_key: NestedKey = "member_probs",
        features_key: NestedKey = "features",
    ) -> None:
        if large_batch < 1:
            raise ValueError(f"large_batch must be >= 1, got {large_batch}.")
        self.large_batch = large_batch
        self.probs_key = probs_key
        self.features_key = features_key

    @property
    def informed(self) -> bool:
        """Whether the selector scores candidates (and so oversamples them)."""
        return self.reads_probs or self.reads_features

    def num_candidates(self, k: int) -> int:
        return k * self.large_batch if self.informed else k

    def _get(self, candidates: TensorDictBase, key: NestedKey, what: str) -> torch.Tensor:
        value = candidates.get(key, None)
        if value is None:
            raise KeyError(f"{type(self).__name__} needs '{key}' ({what}) in the candidates.")
        return value

    def _probs(self, candidates: TensorDictBase) -> torch.Tensor:
        probs = self._get(candidates, self.probs_key, "per-member P[segment 1 preferred], [N, E]")
        if probs.ndim != 2:
            raise ValueError(
                f"'{self.probs_key}' must have shape [N, E], got {tuple(probs.shape)}."
            )
        return probs

    @abc.abstractmethod
    def select(
        self, candidates: TensorDictBase, k: int, labelled: TensorDictBase | None = None
    ) -> torch.Tensor:
        """Indices ``[min(k, N)]`` of the chosen candidates."""


class UniformSelector(QuerySelector):
    """Uniformly random pairs (PEBBLE's first round).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> selector = UniformSelector(seed=0)
        >>> selector.select(TensorDict(batch_size=[10]), 3).shape
        torch.Size([3])
    """

    def __init__(self, seed: int | None = None, **kwargs) -> None:
        super().__init__(**kwargs)
        self.generator = torch.Generator()
        if seed is not None:
            self.generator.manual_seed(seed)

    def select(self, candidates, k, labelled=None):
        n = candidates.batch_size[0]
        return torch.randperm(n, generator=self.generator)[: min(k, n)]


class DisagreementSelector(QuerySelector):
    """Pairs on which the ensemble members disagree most (std of their ``P[1 > 0]``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> probs = torch.tensor([[0.5, 0.5], [0.1, 0.9], [0.4, 0.6]])
        >>> DisagreementSelector().select(TensorDict(member_probs=probs, batch_size=[3]), 1)
        tensor([1])
    """

    reads_probs = True

    def select(self, candidates, k, labelled=None):
        return _top_k(preference_disagreement(self._probs(candidates)), k)


def preference_disagreement(probs: torch.Tensor) -> torch.Tensor:
    """Std over members of ``P[1 > 0]``, ``[N]``."""
    return probs.std(-1, unbiased=False)


def preference_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Mean over members of the binary entropy of ``P[1 > 0]``, ``[N]``."""
    p = probs.clamp(1e-8, 1 - 1e-8)
    return -(p * p.log() + (1 - p) * (1 - p).log()).mean(-1)


class EntropySelector(QuerySelector):
    """Pairs whose predicted preference is most uncertain (largest entropy).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> probs = torch.tensor([[0.99, 0.98], [0.5, 0.55], [0.1, 0.05]])
        >>> EntropySelector().select(TensorDict(member_probs=probs, batch_size=[3]), 1)
        tensor([1])
    """

    reads_probs = True

    def select(self, candidates, k, labelled=None):
        return _top_k(preference_entropy(self._probs(candidates)), k)


class KCenterSelector(QuerySelector):
    """Pairs that cover the feature space (greedy k-center, labelled pairs as centres).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> features = torch.tensor([[0.0, 0.0], [0.1, 0.0], [5.0, 5.0], [5.1, 5.0]])
        >>> picks = KCenterSelector().select(TensorDict(features=features, batch_size=[4]), 2)
        >>> sorted(int(i) // 2 for i in picks)  # one pair from each cluster
        [0, 1]
    """

    reads_features = True

    def _centers(self, labelled):
        if labelled is None or labelled.batch_size[0] == 0:
            return None
        return self._get(labelled, self.features_key, "k-center features of labelled pairs")

    def select(self, candidates, k, labelled=None):
        features = self._get(candidates, self.features_key, "k-center features, [N, D]")
        return k_center_greedy(features.float(), k, self._centers(labelled))


class _KCenterAfterScore(KCenterSelector):
    """Keep the better-scored half of the candidates, then k-center among them (B-Pref)."""

    reads_probs = True

    def _scores(self, candidates) -> torch.Tensor:
        raise NotImplementedError

    def select(self, candidates, k, labelled=None):
        n = candidates.batch_size[0]
        half = _top_k(self._scores(candidates), max(k, n // 2))
        features = self._get(candidates, self.features_key, "k-center features, [N, D]")
        chosen = k_center_greedy(features[half].float(), k, self._centers(labelled))
        return half[chosen]


class KCenterDisagreementSelector(_KCenterAfterScore):
    """k-center among the half of the candidates with the largest disagreement.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> probs = torch.tensor([[0.1, 0.9], [0.5, 0.5], [0.2, 0.8], [0.5, 0.5]])
        >>> features = torch.tensor([[0.0], [0.0], [9.0], [9.0]])
        >>> candidates = TensorDict(member_probs=probs, features=features, batch_size=[4])
        >>> sorted(KCenterDisagreementSelector().select(candidates, 2).tolist())
        [0, 2]
    """

    def _scores(self, candidates):
        return preference_disagreement(self._probs(candidates))


class KCenterEntropySelector(_KCenterAfterScore):
    """k-center among the half of the candidates with the largest entropy.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> probs = torch.tensor([[0.5, 0.5], [0.99, 0.99], [0.5, 0.6], [0.01, 0.02]])
        >>> features = torch.tensor([[0.0], [0.0], [9.0], [9.0]])
        >>> candidates = TensorDict(member_probs=probs, features=features, batch_size=[4])
        >>> sorted(KCenterEntropySelector().select(candidates, 2).tolist())  # the unsure ones
        [0, 2]
    """

    def _scores(self, candidates):
        return preference_entropy(self._probs(candidates))


SELECTORS: dict[str, type[QuerySelector]] = {
    "uniform": UniformSelector,
    "disagreement": DisagreementSelector,
    "entropy": EntropySelector,
    "kcenter": KCenterSelector,
    "kcenter_disagreement": KCenterDisagreementSelector,
    "kcenter_entropy": KCenterEntropySelector,
}


def make_selector(name: str, **kwargs) -> QuerySelector:
    """A selector by name: one of :data:`SELECTORS`.

    Examples:
        >>> make_selector("kcenter_disagreement", large_batch=5).num_candidates(10)
        50
    """
    if name not in SELECTORS:
        raise ValueError(f"Unknown query selector {name!r}; expected one of {list(SELECTORS)}.")
    return SELECTORS[name](**kwargs)
