"""RingCheckpointer: checkpoints of a ring storage that write only the steps added since the last.

A replay buffer or a trajectory store is a ring: steps are appended, and once it
is full each new step overwrites the oldest. Dumping such a storage whole at
every checkpoint (``Storage.dumps``) writes its full capacity, zeros included: a
100k-slot store of 84x84x3 frames is 2.1 GB whatever it holds. Here the steps
written between two checkpoints become one immutable *segment* on disk, written
once; a checkpoint is a small index naming the segments that together hold the
ring's live window (the last ``capacity`` steps). Segments nobody names any more
are deleted, so the disk holds the live window plus the steps since the oldest
checkpoint kept, never two full copies.

Entries rewritten in place after they were appended (a relabelled reward) are
listed as ``mutable_keys``: they are saved whole, for the filled slots, with
every checkpoint (a few bytes per step).

Every segment has a manifest (size and SHA-256 of each file, as the recipe's
checkpoints); :meth:`RingCheckpointer.verify` checks every segment a checkpoint
names, and the index's own consistency, before anything is read back. Segments
are raw little-endian bytes described by JSON (no pickle, nothing imported on load).
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Storage

from torchrl_pref.data.formats import check_format, stamp
from torchrl_pref.data.integrity import (
    IntegrityError,
    refuse_symlinks,
    tensor_bytes,
    verify_manifest,
    write_manifest,
)

INDEX = "index.json"
#: What a segment directory is called (``.tmp`` while it is written): first and last
#: write, and a random tag. Nothing else in the directory is ever read or deleted.
SEGMENT_NAME = re.compile(r"[0-9]{12}-[0-9]{12}-[0-9a-f]{8}")
SCHEMA = "schema.json"
#: The dtypes a segment may hold, by the name written in its schema.
DTYPES = {
    str(dtype).removeprefix("torch."): dtype
    for dtype in (
        torch.bool,
        torch.uint8,
        torch.int8,
        torch.int16,
        torch.int32,
        torch.int64,
        torch.float16,
        torch.bfloat16,
        torch.float32,
        torch.float64,
    )
}


def _describe(data: TensorDict) -> list[dict]:
    """Every leaf's key, dtype and per-step shape, in a stable order."""
    keys = sorted(data.keys(True, True), key=str)
    schema = []
    for key in keys:
        leaf = data.get(key)
        name = str(leaf.dtype).removeprefix("torch.")
        if name not in DTYPES:
            raise TypeError(f"entry {key!r} has dtype {leaf.dtype}, which a segment cannot hold.")
        key = (key,) if isinstance(key, str) else tuple(key)
        schema.append({"key": list(key), "dtype": name, "shape": list(leaf.shape[1:])})
    return schema


def _step_bytes(entry: dict) -> int:
    return int(np.prod(entry["shape"], dtype=np.int64)) * DTYPES[entry["dtype"]].itemsize


def _read_schema(path: Path) -> list[dict]:
    try:
        return _checked_schema(json.loads(path.read_text()))
    except OSError as err:
        raise IntegrityError(f"{path} is not readable ({err}).") from err
    except ValueError as err:
        raise IntegrityError(f"{path} is not a valid schema ({err}).") from err


def _checked_schema(schema: Any) -> list[dict]:
    """``schema`` if every entry names a key, a known dtype and a shape; ValueError otherwise."""
    try:
        for entry in schema:
            if entry["dtype"] not in DTYPES or not all(
                isinstance(d, int) and d >= 0 for d in entry["shape"]
            ):
                raise ValueError(f"bad entry {entry}")
            if not all(isinstance(k, str) for k in entry["key"]) or not entry["key"]:
                raise ValueError(f"bad key in {entry}")
    except (KeyError, TypeError) as err:
        raise ValueError(f"bad schema ({err!r})") from err
    return schema


def _read_rows(path: Path, entry: dict, first: int, rows: int) -> torch.Tensor:
    """Rows ``[first, first + rows)`` of one leaf file."""
    size = _step_bytes(entry)
    raw = np.fromfile(path, dtype=np.uint8, count=rows * size, offset=first * size)
    if raw.size != rows * size:
        raise IntegrityError(f"{path} holds fewer rows than its schema says.")
    tensor = torch.from_numpy(raw).view(DTYPES[entry["dtype"]])
    return tensor.reshape(rows, *entry["shape"])


class RingCheckpointer:
    """Incremental checkpoints of a ring storage (TorchRL ``TensorStorage``) and its write count.

    Slot ``w % capacity`` holds write ``w`` (as TorchRL's round-robin writer and
    :class:`~torchrl_pref.TrajectoryStore` place them). :meth:`save` writes the
    writes made since the previous :meth:`save` (or :meth:`load`) as one segment
    under ``directory`` and the checkpoint's index under ``path``; bytes written
    grow with the steps added, not with the capacity. :meth:`load` puts the live
    window back into an empty storage of the same capacity, slot for slot.

    Args:
        directory: where the segments live, shared by every checkpoint of a run.
        capacity: the ring's slots.
        mutable_keys: entries rewritten in place after they were appended (e.g.
            relabelled rewards); saved whole with every checkpoint.
        chunk: steps copied at a time (bounds the memory a save or load takes).
        root: the run directory ``directory`` lies in (default: its parent); no
            symbolic link between the two is followed (writing or pruning through
            one would touch files outside the run).

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from pathlib import Path
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage
        >>> tmp = tempfile.TemporaryDirectory()
        >>> run = Path(tmp.name)
        >>> storage = LazyTensorStorage(8)
        >>> rings = RingCheckpointer(run / "segments", capacity=8, mutable_keys=["reward"])
        >>> steps = TensorDict(obs=torch.arange(10.0), reward=torch.zeros(10), batch_size=[10])
        >>> storage.set(torch.arange(10) % 8, steps)  # 10 writes into 8 slots
        >>> rings.save(storage, written=10, path=run / "checkpoint")
        >>> restored = LazyTensorStorage(8)
        >>> RingCheckpointer(run / "segments", capacity=8).load(restored, run / "checkpoint")
        10
        >>> restored.get(torch.arange(8))["obs"]
        tensor([8., 9., 2., 3., 4., 5., 6., 7.])
        >>> tmp.cleanup()
    """

    def __init__(
        self,
        directory: str | os.PathLike,
        capacity: int,
        mutable_keys: Iterable[NestedKey] = (),
        chunk: int = 4096,
        root: str | os.PathLike | None = None,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}.")
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}.")
        self.directory = Path(directory)
        self.root = Path(root) if root is not None else self.directory.parent
        self.capacity = capacity
        self.mutable_keys = [unravel_key(key) for key in mutable_keys]
        self.chunk = chunk
        self._written = 0  # write count of the last save or load
        self._segments: list[dict] = []  # what that checkpoint named

    # ------------------------------------------------------------------ saving
    def save(self, storage: Storage, written: int, path: str | os.PathLike) -> None:
        """Write the steps added since the last save as a segment, and the index under ``path``.

        Args:
            storage: the ring; slots ``[0, min(written, capacity))`` are filled.
            written: writes made since the ring was created (overwritten ones included).
            path: this checkpoint's directory for the ring (``index.json`` and the
                mutable entries); the caller commits it (e.g. in a manifest).
        """
        if written < self._written:
            raise ValueError(
                f"written={written} is behind the last checkpoint's {self._written}; a ring "
                "only grows (load the checkpoint you resume from first)."
            )
        filled = min(written, self.capacity)
        if len(storage) != filled:
            raise ValueError(
                f"the storage holds {len(storage)} steps, but {written} writes into "
                f"{self.capacity} slots fill {filled}."
            )
        oldest = written - filled
        segments = [s for s in self._segments if s["last"] > oldest]
        first = max(self._written, oldest)
        if written > first:
            segments.append(self._write_segment(storage, first, written))
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        mutable = self._write_mutable(storage, filled, path)
        index = {
            **stamp("ring index"),
            "capacity": self.capacity,
            "written": written,
            "segments": segments,
            "mutable": mutable,
        }
        (path / INDEX).write_text(json.dumps(index, indent=1))
        self._written, self._segments = written, segments

    def _segments_dir(self) -> Path:
        return refuse_symlinks(self.directory, self.root)

    def _write_segment(self, storage: Storage, first: int, last: int) -> dict:
        self._segments_dir()
        name = f"{first:012d}-{last:012d}-{secrets.token_hex(4)}"
        tmp = self.directory / f"{name}.tmp"
        tmp.mkdir(parents=True)
        schema, files = None, []
        try:
            for start in range(first, last, self.chunk):
                writes = torch.arange(start, min(start + self.chunk, last))
                data = storage.get(writes % self.capacity)
                if schema is None:
                    schema = _describe(data)
                    files = [open(tmp / f"{i}.bin", "wb") for i in range(len(schema))]  # noqa: SIM115
                for entry, f in zip(schema, files, strict=True):
                    f.write(tensor_bytes(data.get(tuple(entry["key"]))))
        finally:
            for f in files:
                f.close()
        (tmp / SCHEMA).write_text(json.dumps(schema))
        write_manifest(tmp)
        os.replace(tmp, self.directory / name)
        return {"name": name, "first": first, "last": last}

    def _write_mutable(self, storage: Storage, filled: int, path: Path) -> list[dict]:
        if not self.mutable_keys or not filled:
            return []
        live = storage.get(slice(0, filled))
        data = TensorDict({key: live.get(key) for key in self.mutable_keys}, batch_size=[filled])
        (path / "mutable").mkdir(exist_ok=True)
        schema = _describe(data)
        for i, entry in enumerate(schema):
            (path / "mutable" / f"{i}.bin").write_bytes(tensor_bytes(data.get(tuple(entry["key"]))))
        return schema

    def prune(self, checkpoints: Iterable[str | os.PathLike]) -> None:
        """Delete the segments (and unfinished ones) none of ``checkpoints`` names.

        Args:
            checkpoints: the ring's directories of every checkpoint kept (``path``
                of :meth:`save`); one whose index does not read keeps nothing.
        """
        named = {s["name"] for s in self._segments}
        for path in checkpoints:
            try:
                named |= {
                    s["name"] for s in json.loads((Path(path) / INDEX).read_text())["segments"]
                }
            except (OSError, ValueError, KeyError, TypeError):
                continue
        if not self._segments_dir().is_dir():
            return
        for entry in self.directory.iterdir():
            ours = SEGMENT_NAME.fullmatch(entry.name.removesuffix(".tmp"))
            if ours and entry.name not in named and not entry.is_symlink():
                shutil.rmtree(entry, ignore_errors=True)

    # ----------------------------------------------------------------- loading
    def _read_index(self, path: Path) -> dict:
        where = path / INDEX
        try:
            index = json.loads(where.read_text())
            capacity, written = int(index["capacity"]), int(index["written"])
            segments: list[dict[str, Any]] = [
                {"name": str(s["name"]), "first": int(s["first"]), "last": int(s["last"])}
                for s in index["segments"]
            ]
            mutable = _checked_schema(index["mutable"])
        except FileNotFoundError as err:
            raise IntegrityError(f"{where} is missing.") from err
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise IntegrityError(f"{where} is not a valid index ({err}).") from err
        # indexes before versions (torchrl_pref 0.1.0) are format 0
        check_format(where, "ring index", index.get("format_version", 0), index.get("versions"))
        if capacity != self.capacity:
            raise ValueError(f"{where} is a ring of {capacity} slots, not {self.capacity}.")
        # the segments must cover the live window exactly, oldest first
        expect = written - min(written, capacity)
        for s in segments:
            bad_name = not SEGMENT_NAME.fullmatch(s["name"])  # no path can be named
            if s["first"] > expect or s["last"] <= s["first"] or bad_name:
                raise IntegrityError(f"{where}: segment {s} does not follow the previous one.")
            expect = s["last"]
        if expect != written:
            raise IntegrityError(f"{where}: the segments end at write {expect}, not {written}.")
        return {"written": written, "segments": segments, "mutable": mutable}

    def verify(self, path: str | os.PathLike) -> None:
        """Check the index under ``path`` and every file of every segment it names.

        Raises:
            IntegrityError: naming the index or the segment file that differs.
        """
        path = Path(path)
        index = self._read_index(path)
        self._segments_dir()
        for s in index["segments"]:
            segment = self.directory / s["name"]
            if segment.is_symlink():
                raise IntegrityError(f"{segment} is a symbolic link, not a segment it wrote.")
            if not segment.is_dir():
                raise IntegrityError(f"{segment} is missing; {path / INDEX} names it.")
            verify_manifest(segment)
            schema = _read_schema(segment / SCHEMA)
            for i, entry in enumerate(schema):
                size = (segment / f"{i}.bin").stat().st_size
                if size != (s["last"] - s["first"]) * _step_bytes(entry):
                    raise IntegrityError(f"{segment / f'{i}.bin'} does not hold {s} steps.")
        schema = index["mutable"]
        filled = min(index["written"], self.capacity)
        for i, entry in enumerate(schema):
            file = path / "mutable" / f"{i}.bin"
            if not file.is_file() or file.stat().st_size != filled * _step_bytes(entry):
                raise IntegrityError(f"{file} is missing or does not hold {filled} steps.")

    def load(self, storage: Storage, path: str | os.PathLike, verify: bool = True) -> int:
        """Fill an empty ``storage`` with the live window the checkpoint at ``path`` names.

        Args:
            storage: an empty storage of ``capacity`` slots.
            path: the ring's directory of the checkpoint.
            verify: check every file first (see :meth:`verify`); skip only when done.

        Returns:
            The write count saved (set it on the writer: cursor ``written % capacity``).
        """
        path = Path(path)
        if len(storage):  # before hashing every segment
            raise ValueError(f"load into an empty storage; this one holds {len(storage)} steps.")
        if verify:
            self.verify(path)
        index = self._read_index(path)
        written = index["written"]
        oldest = written - min(written, self.capacity)
        for s in index["segments"]:
            segment = self.directory / s["name"]
            schema = _read_schema(segment / SCHEMA)
            for start in range(max(s["first"], oldest), s["last"], self.chunk):
                rows = min(self.chunk, s["last"] - start)
                data = TensorDict(
                    {
                        tuple(entry["key"]): _read_rows(
                            segment / f"{i}.bin", entry, start - s["first"], rows
                        )
                        for i, entry in enumerate(schema)
                    },
                    batch_size=[rows],
                )
                storage.set(torch.arange(start, start + rows) % self.capacity, data)
        filled = min(written, self.capacity)
        if index["mutable"]:
            live = storage.get(slice(0, filled))
            for i, entry in enumerate(index["mutable"]):
                rows = _read_rows(path / "mutable" / f"{i}.bin", entry, 0, filled)
                live.get(tuple(entry["key"])).copy_(rows)
        self._written, self._segments = written, index["segments"]
        return written
