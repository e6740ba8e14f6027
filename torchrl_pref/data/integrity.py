"""Integrity of what runs leave on disk: checksums, manifests and the error they raise.

A checkpoint directory gets a ``manifest.json`` (every file's size and SHA-256)
as the last thing written; :func:`verify_manifest` checks it before anything is
read back, so a truncated or overwritten file is named instead of resumed from.
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from pathlib import Path

import torch
from tensordict import TensorDictBase

from torchrl_pref.data.errors import IntegrityError
from torchrl_pref.data.formats import check_format, stamp

MANIFEST = "manifest.json"

__all__ = [
    "MANIFEST",
    "IntegrityError",
    "file_digest",
    "pair_checksums",
    "read_json",
    "refuse_symlinks",
    "tensor_bytes",
    "verify_file",
    "verify_manifest",
    "write_manifest",
]


def tensor_bytes(tensor: torch.Tensor) -> memoryview:
    """The raw bytes of a tensor (any dtype, bfloat16 and bool included), without a copy
    when it is contiguous."""
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    return memoryview(flat.view(torch.uint8).numpy())


def pair_checksums(pairs: TensorDictBase) -> list[int]:
    """CRC-32 of each element of a batch ``[B]``, over its leaves in sorted key order."""
    keys = sorted(pairs.keys(True, True), key=str)
    leaves = [pairs.get(key) for key in keys]
    sums = []
    for i in range(pairs.batch_size[0]):
        crc = 0
        for leaf in leaves:
            crc = zlib.crc32(tensor_bytes(leaf[i]), crc)
        sums.append(crc)
    return sums


def file_digest(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def write_manifest(directory: str | os.PathLike) -> Path:
    """Record the size and SHA-256 of every file under ``directory`` in ``manifest.json``.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> _ = (run / "state.pt").write_bytes(b"weights")
        >>> _ = write_manifest(run)
        >>> verify_manifest(run)
        >>> _ = (run / "state.pt").write_bytes(b"weigh")  # truncated
        >>> verify_manifest(run)
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: ...state.pt has 5 bytes, 7 were written.
    """
    directory = Path(directory)
    files = {}
    for path in sorted(directory.rglob("*")):
        if path.is_file() and path.name != MANIFEST:
            files[path.relative_to(directory).as_posix()] = {
                "size": path.stat().st_size,
                "sha256": file_digest(path),
            }
    manifest = directory / MANIFEST
    manifest.write_text(json.dumps({**stamp("manifest"), "files": files}, indent=1))
    return manifest


def read_json(path: str | os.PathLike) -> object:
    """The JSON in ``path``, or an :class:`IntegrityError` naming the file.

    Examples:
        >>> import tempfile
        >>> from pathlib import Path
        >>> path = Path(tempfile.mkdtemp()) / "config.json"
        >>> _ = path.write_text('{"domain": "toy"}')
        >>> read_json(path)
        {'domain': 'toy'}
        >>> _ = path.write_text('{"domain": "to')
        >>> read_json(path)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: .../config.json is not valid JSON (...).
    """
    path = Path(path)
    try:
        return json.loads(path.read_bytes().decode("utf-8"))
    except FileNotFoundError as err:
        raise IntegrityError(f"{path} is missing.") from err
    except (OSError, ValueError) as err:  # a directory, unreadable bytes, broken JSON
        raise IntegrityError(f"{path} is not valid JSON ({err}).") from err


def refuse_symlinks(path: str | os.PathLike, root: str | os.PathLike) -> Path:
    """``path`` if neither it nor a directory between it and ``root`` is a symlink.

    A run's files are written, pruned and read only inside its directory: a planted
    link (``stores/replay_buffer -> /elsewhere``) would make the package write or
    delete outside it. ``root`` itself may be a link (a run directory on another disk).

    Raises:
        IntegrityError: naming the link and where it points.
        ValueError: when ``path`` is not inside ``root``.

    Examples:
        >>> import os, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> refuse_symlinks(run / "stores" / "ring", run) == run / "stores" / "ring"
        True
        >>> os.symlink(tempfile.mkdtemp(), run / "stores")
        >>> refuse_symlinks(run / "stores" / "ring", run)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: .../stores is a symbolic link (to ...): ...
    """
    path, root = Path(path), Path(root)
    try:
        parts = path.relative_to(root).parts
    except ValueError as err:
        raise ValueError(f"{path} is not inside {root}.") from err
    if ".." in parts:
        raise ValueError(f"{path} climbs out of {root} ('..').")
    current = root
    for part in parts:
        current = current / part
        if current.is_symlink():
            raise IntegrityError(
                f"{current} is a symbolic link (to {os.readlink(current)}): refused, since "
                f"writing or pruning through it would touch files outside {root}."
            )
    return path


def verify_file(path: Path, size: int, sha256: str | None, listed_by: str) -> None:
    """``path`` holds what was written: present, ``size`` bytes, SHA-256 ``sha256`` (None:
    the size only).

    Raises:
        IntegrityError: naming ``path`` (and ``listed_by``, what recorded it).
    """
    if not path.is_file():
        raise IntegrityError(f"{path} is missing; {listed_by} lists it.")
    if path.stat().st_size != size:
        raise IntegrityError(f"{path} has {path.stat().st_size} bytes, {size} were written.")
    if sha256 is not None and file_digest(path) != sha256:
        raise IntegrityError(f"{path} differs from what was written (SHA-256 mismatch).")


def verify_manifest(directory: str | os.PathLike) -> None:
    """Check every file ``manifest.json`` lists: present, same size, same SHA-256.

    Raises:
        IntegrityError: naming the first file that differs (or the manifest itself).
    """
    directory = Path(directory)
    manifest = directory / MANIFEST
    try:
        content = json.loads(manifest.read_text())
        files = content["files"]
        entries = [(name, int(e["size"]), str(e["sha256"])) for name, e in files.items()]
    except FileNotFoundError as err:
        raise IntegrityError(f"{manifest} is missing: the checkpoint was never finished.") from err
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise IntegrityError(f"{manifest} is not a valid manifest ({err}).") from err
    # manifests before versions (torchrl_pref 0.1.0) are format 0
    check_format(manifest, "manifest", content.get("format_version", 0), content.get("versions"))
    for name, size, digest in entries:
        if Path(name).is_absolute() or ".." in Path(name).parts:
            raise IntegrityError(f"{manifest} lists {name!r}, which is not inside {directory}.")
        path = directory / name
        if path.is_symlink():
            raise IntegrityError(f"{path} is a symbolic link; the manifest lists a file.")
        verify_file(path, size, digest, "the manifest")
