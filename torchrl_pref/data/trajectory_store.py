"""TrajectoryStore: recent episodes, stored once, and the segments drawn from them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import LazyMemmapStorage, LazyTensorStorage, Storage

Split = Literal["train", "heldout", "all"]
SPLITS = ("train", "heldout", "all")


@dataclass
class _Episode:
    writes: list[torch.Tensor] = field(default_factory=list)  # global write index per step

    def indices(self) -> torch.Tensor:
        """All write indices, in order; the pieces are joined once, not on every call."""
        if len(self.writes) > 1:
            self.writes = [torch.cat(self.writes)]
        return self.writes[0] if self.writes else torch.empty(0, dtype=torch.long)

    def ended_before(self, write: int) -> bool:
        """Whether every step of this (non-empty) episode was written before ``write``."""
        return bool(self.writes) and int(self.writes[-1][-1]) < write


class TrajectoryStore:
    """A circular store of the most recent steps, grouped into episodes, for query segments.

    Steps are written once (frames stay uint8) into a TorchRL storage
    (``LazyTensorStorage`` in RAM or ``LazyMemmapStorage`` on disk). Each
    ``extend`` call takes a time-ordered batch ``[T]`` from one environment, or
    ``[B, T]`` from ``B`` environments (stream ``b`` continues stream ``b`` of the
    previous call, as a collector's batches do). A new episode starts where
    ``init_key`` is set or after a step whose ``done_key`` is set.

    :meth:`sample_segments` picks a step uniformly among the stored steps of the
    episodes that can hold a segment, then places the segment of ``length``
    steps around it at a uniform offset, clamped inside the episode. Unlike a
    uniform start, every step, the last one of an episode included, can be in a
    segment (MountainCar's +100 flag step ends its episode). Episodes with fewer
    than ``length`` stored steps are skipped. ``SliceSampler`` draws uniform starts,
    so it is not used here.

    **Held-out episodes.** With ``holdout_every=k``, every ``k``-th episode
    (episode ids ``e`` with ``(e + holdout_offset) % k == 0``, a rule seeded by
    the offset) is set aside: segments for queries (``split="train"``, the
    default) never come from it, and ``split="heldout"`` draws only from such
    episodes, so a learned reward is scored on episodes that never became queries.

    Args:
        capacity: steps kept; the oldest are overwritten first.
        storage: ``"memory"`` (default), ``"memmap"``, or a TorchRL ``Storage``.
        scratch_dir: directory of the memmap storage.
        init_key: flag marking an episode's first step.
        done_key: flag marking an episode's last step.
        device: where the memory storage lives.
        holdout_every: set every ``k``-th episode aside (0: none).
        holdout_offset: which residue is held out (e.g. the run's seed).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> store = TrajectoryStore(capacity=1000)
        >>> steps = TensorDict(
        ...     pixels=torch.zeros(100, 3, 8, 8, dtype=torch.uint8),
        ...     is_init=(torch.arange(100) % 25 == 0).unsqueeze(-1), batch_size=[100])
        >>> store.extend(steps)
        >>> store.num_episodes, len(store)
        (4, 100)
        >>> store.sample_segments(6, length=10).batch_size
        torch.Size([6, 10])
    """

    def __init__(
        self,
        capacity: int,
        storage: str | Storage = "memory",
        scratch_dir: str | None = None,
        init_key: NestedKey = "is_init",
        done_key: NestedKey = ("next", "done"),
        device: str | torch.device = "cpu",
        holdout_every: int = 0,
        holdout_offset: int = 0,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}.")
        if holdout_every < 0 or holdout_every == 1:
            raise ValueError(
                f"holdout_every must be 0 (none) or >= 2 (one episode in k), got {holdout_every}."
            )
        self.holdout_every, self.holdout_offset = holdout_every, holdout_offset
        if isinstance(storage, Storage):
            self.storage = storage
        elif storage == "memory":
            self.storage = LazyTensorStorage(capacity, device=device)
        elif storage == "memmap":
            self.storage = LazyMemmapStorage(capacity, scratch_dir=scratch_dir)
        else:
            raise ValueError(
                f"Unknown storage {storage!r}; expected 'memory', 'memmap' or a Storage."
            )
        self.capacity = capacity
        self.init_key = init_key
        self.done_key = done_key
        self._written = 0  # global write counter
        self._episodes: dict[int, _Episode] = {}
        self._stream_episode: dict[int, int] = {}  # stream -> open episode id
        self._stream_done: dict[int, bool] = {}
        self._next_episode = 0

    def __len__(self) -> int:
        return min(self._written, self.capacity)

    @property
    def num_written(self) -> int:
        """Steps written since the store was created (overwritten ones included)."""
        return self._written

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    def _oldest_valid(self) -> int:
        return max(0, self._written - self.capacity)

    def _flag(self, steps: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
        flag = steps.get(key, None)
        if flag is None:
            return None
        return flag.reshape(steps.batch_size).bool().cpu()

    def extend(self, steps: TensorDictBase) -> None:
        """Append time-ordered steps ``[T]`` (one stream) or ``[B, T]`` (B streams)."""
        if steps.batch_dims == 1:
            steps = steps.unsqueeze(0)
        if steps.batch_dims != 2:
            raise ValueError(f"steps must have batch [T] or [B, T], got {tuple(steps.batch_size)}.")
        n_streams, n_steps = steps.batch_size
        if n_streams * n_steps == 0:
            return
        init = self._flag(steps, self.init_key)
        done = self._flag(steps, self.done_key)
        # Episode id of every step, stream by stream; writes go time-major.
        episode_ids = torch.empty(n_streams, n_steps, dtype=torch.long)
        for b in range(n_streams):
            starts = torch.zeros(n_steps, dtype=torch.bool)
            if init is not None:
                starts |= init[b]
            if done is not None:
                starts[1:] |= done[b, :-1]
            current = self._stream_episode.get(b)
            if current is None or self._stream_done.get(b, True):
                starts[0] = True
            count = starts.cumsum(0)
            new_ids = self._next_episode + count - 1
            episode_ids[b] = torch.where(count > 0, new_ids, torch.full_like(new_ids, current or 0))
            for episode in range(self._next_episode, self._next_episode + int(count[-1])):
                self._episodes[episode] = _Episode()
            self._next_episode += int(count[-1])
            self._stream_episode[b] = int(episode_ids[b, -1])
            self._stream_done[b] = bool(done[b, -1]) if done is not None else False
        flat = steps.transpose(0, 1).reshape(-1)  # time-major: t0 of every stream, then t1...
        writes = self._written + torch.arange(flat.batch_size[0])
        self.storage.set(writes % self.capacity, flat)
        flat_ids = episode_ids.transpose(0, 1).reshape(-1)
        for episode in flat_ids.unique().tolist():
            self._episodes[episode].writes.append(writes[flat_ids == episode])
        self._written += flat.batch_size[0]
        self._forget_overwritten()

    def _forget_overwritten(self) -> None:
        oldest = self._oldest_valid()
        open_episodes = set(self._stream_episode.values())
        for episode in list(self._episodes):
            if self._episodes[episode].ended_before(oldest) and episode not in open_episodes:
                del self._episodes[episode]

    def state_dict(self) -> dict:
        """The episode bookkeeping and write count (tensors and plain numbers): with the
        storage's steps (e.g. through :class:`~torchrl_pref.RingCheckpointer`), the store."""
        return {
            "capacity": self.capacity,
            "written": self._written,
            "episodes": {e: ep.indices() for e, ep in self._episodes.items()},
            "stream_episode": self._stream_episode,
            "stream_done": self._stream_done,
            "next_episode": self._next_episode,
        }

    def load_state_dict(self, state: dict) -> None:
        """Restore :meth:`state_dict` (the storage's steps are restored apart)."""
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"the state is of a store of capacity {state['capacity']}, not {self.capacity}."
            )
        self._written = int(state["written"])
        self._episodes = {int(e): _Episode([idx]) for e, idx in state["episodes"].items()}
        self._stream_episode = dict(state["stream_episode"])
        self._stream_done = dict(state["stream_done"])
        self._next_episode = int(state["next_episode"])

    def dumps(self, path: str | Path) -> None:
        """Write the whole storage (its full capacity) and the bookkeeping under ``path``.

        A run's periodic checkpoints use :class:`~torchrl_pref.RingCheckpointer`
        instead, which writes only the steps added since the previous checkpoint.
        """
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        if len(self):
            self.storage.dumps(path / "storage")
        torch.save(self.state_dict(), path / "meta.pt")

    def loads(self, path: str | Path) -> None:
        """Restore what :meth:`dumps` wrote (into a store of the same capacity)."""
        path = Path(path)
        state = torch.load(path / "meta.pt", weights_only=True)
        if state["capacity"] != self.capacity:
            raise ValueError(
                f"{path} holds a store of capacity {state['capacity']}, not {self.capacity}."
            )
        if (path / "storage").exists():
            self.storage.loads(path / "storage")
        self.load_state_dict(state)

    def is_heldout(self, episode: int) -> bool:
        """Whether episode id ``episode`` is set aside (see the class)."""
        k = self.holdout_every
        return k > 0 and (episode + self.holdout_offset) % k == 0

    def _valid_episodes(
        self, length: int, split: Split = "train"
    ) -> tuple[list[torch.Tensor], torch.Tensor]:
        if split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}.")
        oldest = self._oldest_valid()
        valid = []
        for episode_id, episode in self._episodes.items():
            if split != "all" and self.is_heldout(episode_id) != (split == "heldout"):
                continue
            indices = episode.indices()
            indices = indices[indices >= oldest]
            if indices.numel() >= length:
                valid.append(indices)
        lengths = torch.tensor([v.numel() for v in valid], dtype=torch.long)
        return valid, lengths

    def sample_segments(
        self,
        num_segments: int,
        length: int,
        generator: torch.Generator | None = None,
        split: Split = "train",
    ) -> TensorDictBase:
        """``num_segments`` segments ``[num_segments, length]`` of consecutive steps.

        Args:
            num_segments: how many.
            length: steps per segment.
            generator: the draw's random generator.
            split: ``"train"`` (episodes not held out: query candidates),
                ``"heldout"`` (only held-out episodes) or ``"all"``.
        """
        if length < 1:
            raise ValueError(f"length must be >= 1, got {length}.")
        valid, lengths = self._valid_episodes(length, split)
        if not valid:
            longest = max((e.indices().numel() for e in self._episodes.values()), default=0)
            where = {"train": "", "heldout": " held-out", "all": ""}[split]
            raise ValueError(
                f"no stored{where} episode holds a segment of length {length} (longest "
                f"stored: {longest} steps); collect more or shorten the segments."
            )
        ends = lengths.cumsum(0)
        picks = torch.randint(int(ends[-1]), (num_segments,), generator=generator)
        episode = torch.searchsorted(ends, picks, right=True)
        step = picks - (ends[episode] - lengths[episode])
        offset = torch.randint(length, (num_segments,), generator=generator)
        start = torch.minimum((step - offset).clamp_min(0), lengths[episode] - length)
        writes = torch.stack(
            [
                valid[e][s : s + length]
                for e, s in zip(episode.tolist(), start.tolist(), strict=True)
            ]
        )
        segments = self.storage.get(writes.reshape(-1) % self.capacity)
        return segments.reshape(num_segments, length)

    def sample_pairs(
        self,
        num_pairs: int,
        length: int,
        generator: torch.Generator | None = None,
        split: Split = "train",
    ) -> TensorDictBase:
        """``num_pairs`` query pairs ``[num_pairs]``, ``segments`` ``[num_pairs, 2, length]``.

        Both segments of every pair are drawn as by :meth:`sample_segments`, from
        the same ``split``.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> store = TrajectoryStore(capacity=100)
            >>> store.extend(TensorDict(pixels=torch.zeros(100, 1, 4, 4), batch_size=[100]))
            >>> store.sample_pairs(3, length=10)["segments"].batch_size
            torch.Size([3, 2, 10])
        """
        segments = self.sample_segments(2 * num_pairs, length, generator=generator, split=split)
        return TensorDict(segments=segments.reshape(num_pairs, 2, length), batch_size=[num_pairs])
