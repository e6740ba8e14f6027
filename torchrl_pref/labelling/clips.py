"""The frames of published queries on disk, and their clips rendered once, on demand."""

from __future__ import annotations

import json
import os
import threading
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pref.data.formats import check_format, stamp
from torchrl_pref.data.integrity import (
    IntegrityError,
    exclusive_temp,
    file_digest,
    read_json,
    refuse_symlinks,
    verify_file,
)
from torchrl_pref.record.video import write_query_clip

#: ``round_XXXXX.pt`` as :meth:`QueryArchive.save_round` writes it since format 2: every
#: leaf under its whole key and every (nested) tensordict's batch size, so reading it back
#: depends on no key order (format 1 was ``TensorDict.to_dict()``, read by its first leaf).
_ROUND_FORMAT = 2


def _key(key) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def _flat_round(pairs: TensorDictBase) -> dict:
    """A round's pairs as plain containers of tensors, whatever their keys' order."""
    return {
        "round_format": _ROUND_FORMAT,
        "batch_size": list(pairs.batch_size),
        "nodes": [
            [list(_key(key)), list(value.batch_size)]
            for key, value in pairs.items(True)
            if isinstance(value, TensorDictBase)
        ],
        "leaves": [[list(_key(key)), value] for key, value in pairs.items(True, True)],
    }


def _first_tensor(tree: dict) -> torch.Tensor | None:
    """The first tensor of a nested dict, depth first (a format-1 round's leaves)."""
    for value in tree.values():
        found = value if isinstance(value, torch.Tensor) else None
        if isinstance(value, dict):
            found = _first_tensor(value)
        if found is not None:
            return found
    return None


def _round_from(state: dict) -> TensorDictBase:
    """The pairs :func:`_flat_round` (format 2) or ``to_dict()`` (format 1) saved."""
    if state.get("round_format") == _ROUND_FORMAT:
        pairs = TensorDict({}, batch_size=state["batch_size"])
        for key, batch_size in sorted(state["nodes"], key=lambda node: len(node[0])):
            pairs.set(tuple(key), TensorDict({}, batch_size=batch_size))
        for key, value in state["leaves"]:
            pairs.set(tuple(key), value)
        return pairs
    if "round_format" in state:
        raise ValueError(f"round format {state['round_format']!r} is not one this version reads")
    # format 1: the batch sizes from the first leaf (its first entry may be a nested
    # tensordict, e.g. ("next", "done") sorted first by a resumed run's trajectory store)
    first = _first_tensor(state["segments"])
    if first is None:
        raise ValueError("the round holds no segment tensor")
    pairs = TensorDict(state, batch_size=first.shape[:1])
    # the segments keep their [B, 2, T] batch, as when they were saved
    pairs["segments"] = TensorDict(state["segments"], batch_size=first.shape[:3])
    return pairs


class QueryArchive:
    """Each round's query pairs saved whole, and an mp4 clip per query made when first asked.

    Paths come from the integer round and query ids only, never from request text.
    Each round's file has a digest beside it (``round_XXXXX.json``: size and SHA-256),
    checked before it is read; links inside ``root`` are refused.

    Args:
        root: directory holding ``round_XXXXX.pt`` and ``clips/``.
        fps: clip frame rate.
        scale: how many screen pixels per frame pixel (no interpolation).

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> archive = QueryArchive(tempfile.mkdtemp())
        >>> pixels = torch.zeros(3, 2, 4, 1, 16, 16, dtype=torch.uint8)
        >>> archive.save_round(0, TensorDict({("segments", "pixels"): pixels}, [3]))
        >>> archive.clip(query_id=7, round_index=0, position=2).name
        '7.mp4'
    """

    def __init__(self, root: str | Path, fps: int = 15, scale: int = 4) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        refuse_symlinks(self.root / "clips", self.root).mkdir(exist_ok=True)
        self.fps, self.scale = fps, scale
        self._lock = threading.Lock()
        self._cache: dict[int, TensorDictBase] = {}

    def rounds(self) -> list[int]:
        """The rounds whose queries are archived."""
        return sorted(int(p.stem[len("round_") :]) for p in self.root.glob("round_*.pt"))

    def _round_path(self, round_index: int) -> Path:
        return self.root / f"round_{int(round_index):05d}.pt"

    def save_round(self, round_index: int, pairs: TensorDictBase) -> None:
        """Write a round's pairs (fsynced, then moved into place) before they are published."""
        path = self._round_path(round_index)
        tmp = path.with_suffix(".tmp")
        with exclusive_temp(tmp) as f:  # created here: never written through a planted link
            torch.save(_flat_round(pairs.cpu()), f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        self._write_digest(path)

    def _write_digest(self, path: Path) -> None:
        tmp = path.with_suffix(".json.tmp")
        digest = {**stamp("query round digest"), "size": path.stat().st_size}
        with exclusive_temp(tmp, "w") as f:
            f.write(json.dumps({**digest, "sha256": file_digest(path)}))
        os.replace(tmp, path.with_suffix(".json"))

    def _verify(self, path: Path) -> None:
        refuse_symlinks(path, self.root)
        digest_path = refuse_symlinks(path.with_suffix(".json"), self.root)
        if not path.is_file():
            raise IntegrityError(f"{path} is missing: the round's queries cannot be shown.")
        if not digest_path.exists():  # archived by an older version: trusted once
            warnings.warn(
                f"{path} has no digest (an older version's); recording one.", stacklevel=3
            )
            self._write_digest(path)
        digest = read_json(digest_path)
        if not isinstance(digest, dict) or {"size", "sha256"} - digest.keys():
            raise IntegrityError(f"{digest_path} is not a digest of {path.name}.")
        check_format(
            digest_path,
            "query round digest",
            digest.get("format_version", 1),
            digest.get("versions"),
        )
        verify_file(path, digest["size"], digest["sha256"], digest_path.name)

    def load_round(self, round_index: int) -> TensorDictBase:
        """A round's pairs as :meth:`save_round` wrote them (any version's format)."""
        if round_index not in self._cache:
            path = self._round_path(round_index)
            self._verify(path)
            try:  # tensors only (weights_only): a pickle in the file is refused
                state = torch.load(path, weights_only=True)
                pairs = _round_from(state)
            except Exception as err:
                raise IntegrityError(
                    f"{path} cannot be read as a round of queries ({type(err).__name__}: {err})."
                ) from err
            self._cache = {round_index: pairs}
        return self._cache[round_index]

    def clip(self, query_id: int, round_index: int, position: int) -> Path:
        """The query's side-by-side clip, rendered the first time it is asked for."""
        path = refuse_symlinks(self.root / "clips" / f"{int(query_id)}.mp4", self.root)
        with self._lock:
            if not path.exists():
                pixels = self.load_round(round_index)["segments", "pixels"][int(position)]
                write_query_clip(pixels, path, fps=self.fps, scale=self.scale)
        return path
