"""PreferenceBuffer: labelled pairs on disk, appended atomically, never lost."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage

_META = "meta.json"
_DATA = "data"


def _fsync(path: Path) -> None:
    """Flush a file's or a directory's entries to disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class PreferenceBuffer:
    """A bounded FIFO of labelled pairs, persisted to a directory as memory-mapped files.

    Each pair (a tensordict ``[2, T]`` of segments plus its ``label``, and any
    other entry, e.g. segment ids or the annotator) is written into one slot of
    memory-mapped files (TorchRL ``TensorStorage`` over a memmap tensordict), so
    the buffer never needs to fit in RAM: Sweep-Into's 10,000 pairs of 2 x 50
    frames of 84x84x3 are ~21 GB. The slots form a ring of ``capacity + 1``; the
    live pairs are ``[start, end)`` of a sequence counter kept in ``meta.json``.

    An append writes the pairs into slots outside the live window (the spare
    slot and those about to be evicted), syncs the data files, then replaces
    ``meta.json`` atomically (write, fsync, rename). A crash at any moment leaves
    either the old or the new ``meta.json``: every label already committed is
    intact, a half-written append is simply not there. When full, the oldest
    pairs are evicted first.

    Reopen a buffer by constructing it on the same directory.

    Args:
        directory: where the buffer lives (created if needed).
        capacity: pairs kept; required to create a buffer, read back when reopening.
        sync: fsync data and metadata on every append (power-loss safe). Without
            it an append still survives the process being killed, as the page
            cache outlives the process.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> buffer = PreferenceBuffer(tempfile.mkdtemp(), capacity=100)
        >>> pairs = TensorDict(
        ...     segments=TensorDict(pixels=torch.zeros(4, 2, 5, 3, 8, 8, dtype=torch.uint8),
        ...                         batch_size=[4, 2, 5]),
        ...     label=torch.tensor([0.0, 1.0, 0.5, 1.0]), batch_size=[4])
        >>> buffer.extend(pairs)  # the pairs' append numbers
        tensor([0, 1, 2, 3])
        >>> len(buffer), buffer.sample(3)["segments", "pixels"].shape
        (4, torch.Size([3, 2, 5, 3, 8, 8]))
        >>> len(PreferenceBuffer(buffer.directory))  # reopened from disk
        4
    """

    def __init__(
        self, directory: str | os.PathLike, capacity: int | None = None, sync: bool = True
    ):
        self.directory = Path(directory)
        self.sync = sync
        meta_path = self.directory / _META
        self._storage: TensorStorage | None = None
        if meta_path.exists():
            meta = json.loads(meta_path.read_text())
            if capacity is not None and capacity != meta["capacity"]:
                raise ValueError(
                    f"{self.directory} holds a buffer of capacity {meta['capacity']}, "
                    f"not {capacity}."
                )
            self.capacity = int(meta["capacity"])
            self._start, self._end = int(meta["start"]), int(meta["end"])
            if self._end > 0:  # data files exist once a first append committed
                data = TensorDict.load_memmap(self.directory / _DATA)
                self._storage = TensorStorage(data, max_size=self.capacity + 1)
        else:
            if capacity is None or capacity < 1:
                raise ValueError(
                    f"no buffer in {self.directory}: pass capacity >= 1 to create one."
                )
            self.directory.mkdir(parents=True, exist_ok=True)
            self.capacity = int(capacity)
            self._start = self._end = 0
            self._commit()

    def __len__(self) -> int:
        return self._end - self._start

    @property
    def num_slots(self) -> int:
        return self.capacity + 1

    def _commit(self) -> None:
        meta = {"capacity": self.capacity, "start": self._start, "end": self._end}
        tmp = self.directory / (_META + ".tmp")
        with open(tmp, "w") as f:
            json.dump(meta, f)
            f.flush()
            if self.sync:
                os.fsync(f.fileno())
        os.replace(tmp, self.directory / _META)
        if self.sync:
            _fsync(self.directory)

    def _allocate(self, pair: TensorDictBase) -> None:
        # Leftovers of a first append that crashed before its commit.
        shutil.rmtree(self.directory / _DATA, ignore_errors=True)
        template = pair[0].expand(self.num_slots).clone()
        data = template.memmap_like(prefix=self.directory / _DATA)
        self._storage = TensorStorage(data, max_size=self.num_slots)

    def _sync_data(self) -> None:
        for path in (self.directory / _DATA).rglob("*.memmap"):
            _fsync(path)

    def extend(self, pairs: TensorDictBase) -> torch.Tensor:
        """Append labelled pairs ``[B]`` (``label`` in [0, 1]) in one atomic commit.

        Returns:
            The pairs' append numbers (0 for the first pair ever appended), which
            a human teacher records to link its answers to the buffer.
        """
        if pairs.batch_dims != 1:
            raise ValueError(f"pairs must have batch [B], got {tuple(pairs.batch_size)}.")
        n = pairs.batch_size[0]
        if n == 0:
            return torch.empty(0, dtype=torch.long)
        if n > self.capacity:
            raise ValueError(f"cannot append {n} pairs to a buffer of capacity {self.capacity}.")
        pairs = pairs.cpu()
        # Everything is checked before anything changes: a refused append leaves the
        # buffer, on disk and in memory, as it was.
        self._validate(pairs)
        if self._storage is None:
            self._allocate(pairs)
        # Evict first so the slots written are never live: a crash mid-write
        # then only touches pairs that are already gone.
        new_start = max(self._start, self._end + n - self.capacity)
        if new_start != self._start:
            self._start = new_start
            self._commit()
        slots = (self._end + torch.arange(n)) % self.num_slots
        self._storage.set(slots, pairs)
        if self.sync:
            self._sync_data()
        self._end += n
        self._commit()
        return torch.arange(self._end - n, self._end)

    def _validate(self, pairs: TensorDictBase) -> None:
        label = pairs.get("label", None)
        if label is None:
            raise KeyError("pairs need a 'label' entry (P[segment 1 preferred]).")
        if not label.is_floating_point():
            raise TypeError(f"'label' must be floating point in [0, 1], got dtype {label.dtype}.")
        if label.shape not in ((pairs.batch_size[0],), (pairs.batch_size[0], 1)):
            raise ValueError(f"'label' must have shape [B] or [B, 1], got {tuple(label.shape)}.")
        bad = (~torch.isfinite(label) | (label < 0) | (label > 1)).reshape(-1)
        if bad.any():
            positions = bad.nonzero().flatten().tolist()
            raise ValueError(
                f"'label' values must lie in [0, 1] (finite); pairs at positions {positions} "
                f"have {label.reshape(-1)[bad].tolist()}."
            )
        if self._storage is None:
            return
        stored = self._storage.get(slice(0, 1))  # one slot: the stored layout
        keys = set(pairs.keys(True, True))
        if keys != set(stored.keys(True, True)):
            raise KeyError(
                f"pairs have entries {sorted(map(str, keys))} but the buffer stores "
                f"{sorted(map(str, stored.keys(True, True)))}."
            )
        for key in keys:
            have, want = pairs.get(key), stored.get(key)
            if have.shape[1:] != want.shape[1:] or have.dtype != want.dtype:
                raise ValueError(
                    f"'{key}' has shape {tuple(have.shape[1:])} and dtype {have.dtype} per "
                    f"pair; the buffer stores {tuple(want.shape[1:])} {want.dtype}."
                )

    def _slots(self, positions: torch.Tensor) -> torch.Tensor:
        return (self._start + positions) % self.num_slots

    def __getitem__(self, index) -> TensorDictBase:
        positions = torch.arange(len(self))[index]
        return self._storage.get(self._slots(positions)).clone()

    def entry(self, key) -> torch.Tensor:
        """One entry of every live pair, oldest first, without reading the others.

        E.g. ``entry(("segments", "observation"))`` for k-center's labelled centres,
        which would otherwise read every stored frame.
        """
        if len(self) == 0:
            raise RuntimeError(f"the preference buffer in {self.directory} is empty.")
        stored = self._storage.get(slice(None))  # a view of the memory-mapped files
        if key not in stored.keys(True, True):
            raise KeyError(
                f"the buffer stores no {key!r}; it has {sorted(map(str, stored.keys(True, True)))}."
            )
        return stored.get(key)[self._slots(torch.arange(len(self)))].clone()

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` pairs drawn uniformly (with replacement) from the live ones."""
        if len(self) == 0:
            raise RuntimeError(f"the preference buffer in {self.directory} is empty.")
        positions = torch.randint(len(self), (batch_size,), generator=generator)
        return self._storage.get(self._slots(positions)).clone()

    def state(self) -> dict[str, int]:
        """Counters for logging and checkpoints."""
        return {
            "size": len(self),
            "start": self._start,
            "end": self._end,
            "capacity": self.capacity,
        }
