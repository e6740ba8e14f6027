"""PreferenceBuffer: labelled pairs on disk, appended atomically, locked, verified."""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import time
import uuid
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TypeGuard

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import TensorStorage

try:
    import fcntl
except ImportError:  # Windows: filelock's lock (PreferenceBuffer._locked)
    fcntl = None  # type: ignore[assignment]  # the module or None, checked before use

from torchrl_pref.data.formats import check_format, stamp
from torchrl_pref.data.integrity import (
    IntegrityError,
    exclusive_temp,
    file_digest,
    fsync_path,
    open_no_link,
    pair_checksums,
    read_json,
    refuse_links_under,
    refuse_symlinks,
    verify_file,
)

_META = "meta.json"
_DATA = "data"
_CHECKSUMS = "checksums"
_LOCK = "lock"


def _is_count(value) -> TypeGuard[int]:
    return isinstance(value, int) and not isinstance(value, bool)


class PreferenceBuffer:
    """A bounded FIFO of labelled pairs, persisted to a directory as memory-mapped files.

    Each pair (a tensordict ``[2, T]`` of segments plus its ``label``, and any
    other entry, e.g. segment ids or the annotator) is written into one slot of
    memory-mapped files (TorchRL ``TensorStorage`` over a memmap tensordict), so
    the buffer never needs to fit in RAM: Sweep-Into's 10,000 pairs of 2 x 50
    frames of 84x84x3 are ~21 GB. The slots form a ring of ``capacity + spare``;
    the live pairs are ``[start, end)`` of a sequence counter kept in ``meta.json``.

    **Crash safety.** An append writes the pairs into slots outside the live
    window (the spare slots) with a CRC-32 of each pair, syncs the data files,
    then replaces ``meta.json`` atomically (write, fsync, rename), which also
    evicts the oldest pairs when full. A crash at any moment leaves either the
    old or the new ``meta.json``: the buffer holds exactly the pairs committed
    before, or those and the new ones. (An append of more than ``spare`` pairs
    to a full buffer has to evict before it writes: a crash during it loses the
    pairs it was evicting, never any other.)

    **Several processes.** Writers take an exclusive ``flock`` on ``lock`` for
    the length of an append; every read takes a shared one and first reloads
    ``meta.json``. Any number of processes (or objects in one process) may
    append to and read one directory: appends are serialised, each sees the
    others', and a reader only ever sees committed pairs.

    **Verification.** Opening a buffer checks ``meta.json``, the size of every
    data file and (``verify=True``) the checksum of every live pair, and names
    the file at fault: a truncated or overwritten file is never read as zeros or
    as labels.

    Reopen a buffer by constructing it on the same directory.

    Args:
        directory: where the buffer lives (created if needed).
        capacity: pairs kept; required to create a buffer, read back when reopening.
        sync: fsync data and metadata on every append (power-loss safe). Without
            it an append still survives the process being killed, as the page
            cache outlives the process.
        verify: check every live pair's checksum when opening (reads the whole
            buffer once: about a second per GB). Sizes and ``meta.json`` are
            always checked.
        lock_timeout: seconds to wait for another process's append before
            raising ``TimeoutError``.
        spare: slots beyond ``capacity``: appends of up to ``spare`` pairs are
            atomic even when the buffer is full. Defaults to ``min(capacity,
            1024)``; read back when reopening.
        root: the directory the buffer must stay inside (a run's): a symbolic link at
            ``directory`` or between it and ``root`` is refused. Defaults to ``directory``,
            which may itself be a link (a buffer on another disk); no link inside it is
            ever followed (files planted as links are refused by name before anything is
            written, temporary files are created exclusively).

    Raises:
        IntegrityError: when a file of the buffer is not what was committed, or is a link.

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
        self,
        directory: str | os.PathLike,
        capacity: int | None = None,
        sync: bool = True,
        verify: bool = True,
        lock_timeout: float = 60.0,
        spare: int | None = None,
        root: str | os.PathLike | None = None,
    ):
        self.directory = Path(directory)
        self.root = self.directory if root is None else Path(root)
        refuse_symlinks(self.directory, self.root)
        self.sync = sync
        self.lock_timeout = lock_timeout
        self.capacity: int
        self.num_slots: int
        self._storage: TensorStorage | None = None
        self._data_id: str | None = None
        self._files: dict[str, int] = {}  # data file -> size, as allocated
        self._digests: dict[str, str] = {}  # tensordict's metadata file -> SHA-256
        self._start = self._end = 0
        if not (self.directory / _META).exists():
            if not _is_count(capacity) or capacity < 1:
                raise ValueError(
                    f"no buffer in {self.directory}: pass an integer capacity >= 1 to create one "
                    f"(got capacity={capacity!r})."
                )
            if spare is not None and (not _is_count(spare) or spare < 1):
                raise ValueError(f"spare must be an integer >= 1, got {spare!r}.")
            self.directory.mkdir(parents=True, exist_ok=True)
        with self._locked(exclusive=True):
            refuse_links_under(self.directory, self.root)  # before anything is read or written
            if (self.directory / _META).exists():  # possibly created meanwhile by another writer
                self._refresh()
                if capacity is not None and capacity != self.capacity:
                    raise ValueError(
                        f"{self.directory} holds a buffer of capacity {self.capacity}, "
                        f"not {capacity}."
                    )
                if self._storage is not None and not (self.directory / _CHECKSUMS).exists():
                    self._write_missing_checksums()
                if verify:
                    self._verify_checksums()
            else:
                if capacity is None:  # the buffer seen above was deleted meanwhile
                    raise ValueError(
                        f"no buffer in {self.directory}: pass an integer capacity >= 1 to "
                        "create one (got capacity=None)."
                    )
                self.capacity = int(capacity)
                self.num_slots = self.capacity + (spare or min(self.capacity, 1024))
                self._commit()

    # ------------------------------------------------------------------ disk state

    @contextlib.contextmanager
    def _locked(self, exclusive: bool) -> Iterator[None]:
        """Writers one at a time, readers beside each other: ``fcntl.flock`` on the
        ``lock`` file (released when the process dies, however it dies), or where
        there is no ``fcntl`` (Windows) filelock's lock on it, taken by readers too."""
        path = self.directory / _LOCK
        try:  # a link (a dangling one would be created outside) is refused by name
            fd = open_no_link(path, os.O_RDWR | os.O_CREAT, 0o644)
        except PermissionError:  # a read-only copy: readers still lock it
            fd = open_no_link(path, os.O_RDONLY)
        if fcntl is None:
            os.close(fd)
            with self._portable_lock(path):
                yield
            return
        try:
            mode = fcntl.LOCK_EX if exclusive else fcntl.LOCK_SH
            deadline = time.monotonic() + self.lock_timeout
            while True:
                try:
                    fcntl.flock(fd, mode | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    if time.monotonic() > deadline:
                        raise TimeoutError(
                            f"{path} stayed locked by another writer for {self.lock_timeout} s."
                        ) from None
                    time.sleep(0.01)
            yield
        finally:
            os.close(fd)  # releases the lock

    @contextlib.contextmanager
    def _portable_lock(self, path: Path) -> Iterator[None]:
        from filelock import FileLock, SoftFileLock, Timeout

        if FileLock is SoftFileLock:  # neither fcntl nor msvcrt: a marker file, not an OS lock
            lock = SoftFileLock(path.with_name(path.name + ".soft"), timeout=self.lock_timeout)
        else:
            # an OS lock, released when its holder dies (no soft fallback), on a file that
            # stays (deleting it would let a waiting writer lock a file the next one no
            # longer sees)
            lock = FileLock(
                path, timeout=self.lock_timeout, fallback_to_soft=False, preserve_lock_file=True
            )
        try:
            lock.acquire(poll_interval=0.01)
        except Timeout:
            raise TimeoutError(
                f"{path} stayed locked by another writer for {self.lock_timeout} s."
            ) from None
        except PermissionError:  # a read-only copy: nobody can write it, readers need no lock
            yield
            return
        try:
            yield
        finally:
            lock.release()

    @contextlib.contextmanager
    def _current(self, exclusive: bool = False) -> Iterator[None]:
        """Under the lock, with the counters another writer may have moved reloaded."""
        with self._locked(exclusive):
            self._refresh()
            yield

    def _read_meta(self) -> dict:
        path = self.directory / _META
        try:
            meta = json.loads(path.read_text())
            capacity, start, end = (meta[k] for k in ("capacity", "start", "end"))
        except (ValueError, KeyError, TypeError) as err:
            raise IntegrityError(f"{path} is not a preference buffer's metadata ({err}).") from err
        counts = all(map(_is_count, (capacity, start, end)))
        if not counts or capacity < 1 or not 0 <= start <= end or end - start > capacity:
            raise IntegrityError(
                f"{path} holds impossible counters: capacity={capacity!r}, start={start!r}, "
                f"end={end!r} (need 0 <= start <= end <= start + capacity)."
            )
        version = check_format(
            path, "preference buffer", meta.get("format_version", 1), meta.get("versions")
        )
        if version < 2:  # written by 0.1.0: one spare slot, and data files without an id
            meta.setdefault("data", "unnamed")
            meta.setdefault("slots", capacity + 1)
        if not _is_count(meta["slots"]) or meta["slots"] <= capacity:
            raise IntegrityError(f"{path} holds impossible slots={meta['slots']!r}.")
        return meta

    def _refresh(self) -> None:
        """Reload the counters another writer may have moved (call under the lock)."""
        meta = self._read_meta()
        self.capacity, self._start, self._end = meta["capacity"], meta["start"], meta["end"]
        self.num_slots = meta["slots"]
        if self._end > 0 and meta["data"] != self._data_id:
            self._files = meta.get("files", {})
            self._digests = meta.get("digests", {})
            self._storage = TensorStorage(self._load_data(), max_size=self.num_slots)
            self._data_id = meta["data"]

    def _legacy_sizes(self) -> dict[str, int]:
        """Each data file's size as tensordict's metadata implies it (0.1.0 kept no sizes)."""
        sizes = {}
        for meta_path in sorted((self.directory / _DATA).rglob("meta.json")):
            meta = read_json(meta_path)
            entries = meta.items() if isinstance(meta, dict) else ()
            for key, leaf in entries:
                if not (isinstance(leaf, dict) and "dtype" in leaf and "shape" in leaf):
                    continue
                try:
                    dtype = getattr(torch, str(leaf["dtype"]).removeprefix("torch."))
                    size = math.prod(int(d) for d in leaf["shape"]) * dtype.itemsize
                except (AttributeError, TypeError, ValueError) as err:
                    raise IntegrityError(f"{meta_path}: {key!r} has no valid shape/dtype.") from err
                path = (meta_path.parent / f"{key}.memmap").relative_to(self.directory)
                sizes[path.as_posix()] = size
        return sizes

    def _check_sizes(self) -> None:
        # Before anything maps the files: mapping a truncated file grows it with zeros.
        # tensordict's metadata gives each file its shape: an edited shape maps the same
        # bytes as other pairs (or grows the file), which sizes alone would not show, so
        # those files are digested too
        for name, size in (self._files or self._legacy_sizes()).items():
            verify_file(
                self.directory / name, size, self._digests.get(name), f"the buffer's {_META}"
            )

    def _load_data(self) -> TensorDictBase:
        # files another writer allocated since this one checked: none may be a link
        refuse_links_under(self.directory / _DATA, self.root)
        refuse_symlinks(self.directory / _CHECKSUMS, self.root)
        self._check_sizes()
        directory = self.directory / _DATA
        try:
            # a pair holds tensors only: a pickled entry is refused, never unpickled
            data = TensorDict.load_memmap(directory, allow_pickle=False)
        except Exception as err:  # tensordict's own metadata is missing, garbage or pickled
            raise IntegrityError(
                f"{directory} cannot be read as the buffer's data files ({type(err).__name__}: "
                f"{err})."
            ) from err
        for key, leaf in data.items(True, True):
            if leaf.shape[:1] != (self.num_slots,) or getattr(leaf, "filename", None) is None:
                raise IntegrityError(
                    f"{directory}: {key!r} has shape {tuple(leaf.shape)}, not "
                    f"[{self.num_slots}, ...] memory-mapped slots."
                )
        return data

    def _commit(self) -> None:
        meta = {
            **stamp("preference buffer"),
            "capacity": self.capacity,
            "slots": self.num_slots,
            "start": self._start,
            "end": self._end,
        }
        if self._data_id is not None:
            meta["data"], meta["files"] = self._data_id, self._files
            meta["digests"] = self._digests
        tmp = self.directory / (_META + ".tmp")
        with exclusive_temp(tmp, "w") as f:
            json.dump(meta, f)
            f.flush()
            if self.sync:
                os.fsync(f.fileno())
        os.replace(tmp, self.directory / _META)
        if self.sync:
            fsync_path(self.directory)

    def _allocate(self, pair: TensorDictBase) -> None:
        # Leftovers of a first append that crashed before its commit (never through a link:
        # rmtree would refuse it silently, and the files would then be written through it).
        shutil.rmtree(refuse_symlinks(self.directory / _DATA, self.root), ignore_errors=True)
        template = pair[0].expand(self.num_slots).clone()
        data = template.memmap_like(prefix=self.directory / _DATA)
        self._zero_checksums()
        self._storage = TensorStorage(data, max_size=self.num_slots)
        self._data_id = uuid.uuid4().hex
        self._record_files()

    def _zero_checksums(self) -> None:
        fd = open_no_link(self.directory / _CHECKSUMS, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
        with os.fdopen(fd, "wb") as f:
            np.zeros(self.num_slots, dtype="<u4").tofile(f)

    def _record_files(self) -> None:
        self._files = {
            path.relative_to(self.directory).as_posix(): path.stat().st_size
            for path in [*sorted((self.directory / _DATA).rglob("*")), self.directory / _CHECKSUMS]
            if path.is_file()
        }
        self._digests = {
            path.relative_to(self.directory).as_posix(): file_digest(path)
            for path in sorted((self.directory / _DATA).rglob("*.json"))
        }

    def _sync_data(self) -> None:
        for path in (self.directory / _DATA).rglob("*.memmap"):
            fsync_path(path)
        fsync_path(self.directory / _CHECKSUMS)

    def _write_checksums(self, slots: torch.Tensor, sums: list[int]) -> None:
        fd = open_no_link(self.directory / _CHECKSUMS, os.O_WRONLY)
        try:
            for slot, crc in zip(slots.tolist(), sums, strict=True):
                os.pwrite(fd, int(crc).to_bytes(4, "little"), 4 * slot)
        finally:
            os.close(fd)

    def _write_missing_checksums(self) -> None:
        # A buffer written before checksums existed: its pairs are trusted once.
        warnings.warn(
            f"{self.directory} has no checksums (written by an older version); "
            "recording them for its current pairs.",
            stacklevel=3,
        )
        self._zero_checksums()
        slots = self._slots(torch.arange(self._end - self._start))
        self._write_checksums(slots, pair_checksums(self._data().get(slots)))
        self._record_files()
        self._commit()

    def _verify_checksums(self) -> None:
        if self._end - self._start == 0:
            return
        stored = np.fromfile(self.directory / _CHECKSUMS, dtype="<u4")
        slots = self._slots(torch.arange(self._end - self._start))
        for first in range(0, len(slots), 256):  # bounded memory for large buffers
            chunk = slots[first : first + 256]
            sums = pair_checksums(self._data().get(chunk))
            for slot, crc in zip(chunk.tolist(), sums, strict=True):
                if int(stored[slot]) != crc:
                    position = first + chunk.tolist().index(slot)
                    raise IntegrityError(
                        f"{self.directory / _DATA}: the pair at position {position} (slot "
                        f"{slot}) differs from what was committed (CRC-32 mismatch); a data "
                        "file was overwritten or damaged."
                    )

    def verify(self) -> None:
        """Check every file and every live pair's checksum now (see ``verify=``)."""
        with self._current():
            self._check_sizes()
            self._verify_checksums()

    # ------------------------------------------------------------------ appends and reads

    def __len__(self) -> int:
        with self._current():
            return self._end - self._start

    def extend(self, pairs: TensorDictBase) -> torch.Tensor:
        """Append labelled pairs ``[B]`` (``label`` in [0, 1]) in one atomic commit.

        Returns:
            The pairs' append numbers (0 for the first pair ever appended), which
            a human teacher records to link its answers to the buffer.
        """
        if not isinstance(pairs, TensorDictBase):
            raise TypeError(f"pairs must be a TensorDict, got {type(pairs).__name__}.")
        if pairs.batch_dims != 1:
            raise ValueError(f"pairs must have batch [B], got {tuple(pairs.batch_size)}.")
        n = pairs.batch_size[0]
        if n == 0:
            return torch.empty(0, dtype=torch.long)
        if n > self.capacity:
            raise ValueError(f"cannot append {n} pairs to a buffer of capacity {self.capacity}.")
        pairs = pairs.cpu()
        with self._current(exclusive=True):
            # Everything is checked before anything changes: a refused append leaves
            # the buffer, on disk and in memory, as it was.
            self._validate(pairs)
            if self._storage is None:
                self._allocate(pairs)
            # Evict first so the slots written are never live: a crash mid-write
            # then only touches pairs that are already gone.
            if self._end + n - self._start > self.num_slots:  # not enough spare slots
                self._start = self._end + n - self.num_slots
                self._commit()
            slots = (self._end + torch.arange(n)) % self.num_slots
            self._data().set(slots, pairs)
            self._write_checksums(slots, pair_checksums(pairs))
            if self.sync:
                self._sync_data()
            self._end += n
            self._start = max(self._start, self._end - self.capacity)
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

    def _data(self) -> TensorStorage:
        # set by the first append, or when a non-empty buffer is read
        if self._storage is None:
            raise RuntimeError(f"the preference buffer in {self.directory} holds no data yet.")
        return self._storage

    def _slots(self, positions: torch.Tensor) -> torch.Tensor:
        return (self._start + positions) % self.num_slots

    def _live(self) -> int:
        if self._end == self._start:
            raise RuntimeError(f"the preference buffer in {self.directory} is empty.")
        return self._end - self._start

    def __getitem__(self, index) -> TensorDictBase:
        with self._current():
            positions = torch.arange(self._end - self._start)[index]
            if self._storage is None:  # nothing ever committed: an empty selection
                raise RuntimeError(f"the preference buffer in {self.directory} is empty.")
            return self._storage.get(self._slots(positions)).clone()

    def entry(self, key) -> torch.Tensor:
        """One entry of every live pair, oldest first, without reading the others.

        E.g. ``entry(("segments", "observation"))`` for k-center's labelled centres,
        which would otherwise read every stored frame.
        """
        with self._current():
            live = self._live()
            stored = self._data().get(slice(None))  # a view of the memory-mapped files
            if key not in stored.keys(True, True):
                raise KeyError(
                    f"the buffer stores no {key!r}; it has "
                    f"{sorted(map(str, stored.keys(True, True)))}."
                )
            return stored.get(key)[self._slots(torch.arange(live))].clone()

    def sample(self, batch_size: int, generator: torch.Generator | None = None) -> TensorDictBase:
        """``batch_size`` pairs drawn uniformly (with replacement) from the live ones."""
        with self._current():
            positions = torch.randint(self._live(), (batch_size,), generator=generator)
            return self._data().get(self._slots(positions)).clone()

    def state(self) -> dict[str, int]:
        """Counters for logging and checkpoints."""
        with self._current():
            return {
                "size": self._end - self._start,
                "start": self._start,
                "end": self._end,
                "capacity": self.capacity,
            }
