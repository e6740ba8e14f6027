"""Integrity of what runs leave on disk: checksums, manifests and the error they raise.

A checkpoint directory gets a ``manifest.json`` (every file's size and SHA-256)
as the last thing written; :func:`verify_manifest` checks it before anything is
read back, so a truncated or overwritten file is named instead of resumed from.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import IO, Any

import torch
from tensordict import TensorDictBase

from torchrl_pref.data.errors import IntegrityError
from torchrl_pref.data.formats import check_format, stamp

MANIFEST = "manifest.json"

_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)

__all__ = [
    "MANIFEST",
    "IntegrityError",
    "exclusive_temp",
    "file_digest",
    "open_no_link",
    "pair_checksums",
    "read_json",
    "refuse_links_under",
    "refuse_symlinks",
    "safe_append_text",
    "safe_write_bytes",
    "safe_write_text",
    "tensor_bytes",
    "verify_file",
    "verify_manifest",
    "write_manifest",
]


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's bytes, or a directory's entries, to disk (a rename is durable once
    its directory is flushed)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def tensor_bytes(tensor: torch.Tensor) -> memoryview:
    """The raw bytes of a tensor (any dtype, bfloat16 and bool included), without a copy
    when it is contiguous."""
    flat = tensor.detach().cpu().contiguous().reshape(-1)
    # numpy's stubs declare ndarray.__buffer__ for Python >= 3.12 only
    return memoryview(flat.view(torch.uint8).numpy())  # type: ignore[arg-type]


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


def read_json(path: str | os.PathLike) -> Any:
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
            raise IntegrityError(_link_refused(current, root))
    return path


def _link_refused(link: Path, root: Path) -> str:
    try:
        target = os.readlink(link)
    except OSError:  # gone meanwhile
        target = "?"
    return (
        f"{link} is a symbolic link (to {target}): refused, since writing or pruning "
        f"through it would touch files outside {root}."
    )


def refuse_links_under(
    path: str | os.PathLike,
    root: str | os.PathLike,
    allowed: Callable[[Path], bool] | None = None,
) -> Path:
    """``path`` if no directory between it and ``root``, nor ``path``, nor anything under it
    is a symbolic link (``root`` itself may be one): what a writer checks before it writes
    into a directory tree it did not just create.

    Links are never followed while looking (one to a directory is named, not entered);
    ``allowed(link)`` may accept a link another program made and replaces itself (wandb's
    ``latest-run``).

    Raises:
        IntegrityError: naming the first link found and where it points.
        ValueError: when ``path`` is not inside ``root``.

    Examples:
        >>> import os, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> (run / "preferences" / "data").mkdir(parents=True)
        >>> refuse_links_under(run / "preferences", run) == run / "preferences"
        True
        >>> os.symlink(tempfile.mkdtemp(), run / "preferences" / "data" / "segments")
        >>> refuse_links_under(run / "preferences", run)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: .../data/segments is a symbolic link ...
    """
    path, root = refuse_symlinks(path, root), Path(root)
    if path.is_dir():
        for parent, dirs, files in os.walk(path):  # links to directories listed, not entered
            for name in sorted(dirs + files):
                child = Path(parent) / name
                if child.is_symlink() and not (allowed is not None and allowed(child)):
                    raise IntegrityError(_link_refused(child, root))
    return path


def open_no_link(path: str | os.PathLike[str], flags: int, mode: int = 0o666) -> int:
    """``os.open(path, flags | O_NOFOLLOW)``: a link at ``path`` (dangling ones included,
    which ``O_CREAT`` would otherwise create outside) is refused naming it.

    Raises:
        IntegrityError: ``path`` is a symbolic link.
    """
    try:
        return os.open(path, flags | _NOFOLLOW | _CLOEXEC, mode)
    except OSError as err:
        if err.errno == errno.ELOOP or Path(path).is_symlink():
            raise IntegrityError(
                f"{path} is a symbolic link (to {os.readlink(path)}): refused, a file of "
                "its own is written here."
            ) from err
        raise


def exclusive_temp(path: str | os.PathLike, mode: str = "wb", **kwargs) -> IO:
    """``path`` opened for writing, created by this call: an existing name is never followed.

    For a temporary file that is moved into place once written. A symbolic link at
    ``path`` is refused by name; a regular file there (left by a writer killed before its
    rename) is removed first; the file is then created with ``O_CREAT | O_EXCL``, which
    never follows a link (one planted meanwhile fails the call). ``kwargs`` go to
    ``os.fdopen`` (e.g. ``newline=""``).

    Raises:
        IntegrityError: naming ``path`` when it is a link, a directory, or appeared meanwhile.

    Examples:
        >>> import os, tempfile
        >>> from pathlib import Path
        >>> tmp = Path(tempfile.mkdtemp()) / "meta.json.tmp"
        >>> with exclusive_temp(tmp, "w") as f:
        ...     _ = f.write("{}")
        >>> os.symlink(tempfile.mkdtemp(), tmp.with_name("config.json.tmp"))
        >>> exclusive_temp(tmp.with_name("config.json.tmp"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: .../config.json.tmp is a symbolic link ...
    """
    path = Path(path)
    if path.is_symlink():
        raise IntegrityError(
            f"{path} is a symbolic link (to {os.readlink(path)}): refused, a temporary file "
            "is created here, never written through an existing name."
        )
    if path.is_dir():
        raise IntegrityError(f"{path} is a directory: refused, a temporary file is created here.")
    with contextlib.suppress(FileNotFoundError):
        path.unlink()  # a killed writer's leftover
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | _NOFOLLOW | _CLOEXEC
    try:
        fd = os.open(path, flags, 0o666)
    except FileExistsError as err:
        raise IntegrityError(
            f"{path} appeared while it was being created (another writer, or a link planted "
            "meanwhile): refused."
        ) from err
    return os.fdopen(fd, mode, **kwargs)


def safe_write_bytes(
    path: str | os.PathLike, data: bytes, root: str | os.PathLike, sync: bool = False
) -> Path:
    """Write ``data`` to ``path`` inside ``root`` atomically, through no link.

    A link between ``root`` and ``path``, or at ``path``, is refused by name before
    anything is written; the bytes go to ``<name>.tmp`` beside it (:func:`exclusive_temp`),
    which then replaces ``path`` (a reader sees the old file or the new one). ``sync``
    also fsyncs the file and its directory. Missing directories are created.

    Raises:
        IntegrityError: naming the link.
        ValueError: when ``path`` is not inside ``root``.

    Examples:
        >>> import os, tempfile
        >>> from pathlib import Path
        >>> run = Path(tempfile.mkdtemp())
        >>> safe_write_text(run / "summary.yaml", "frames: 400\\n", run).read_text()
        'frames: 400\\n'
        >>> os.symlink(tempfile.mkdtemp() + "/elsewhere.yaml", run / "config.yaml")
        >>> safe_write_text(run / "config.yaml", "seed: 0\\n", run)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: .../config.yaml is a symbolic link ...
    """
    path = refuse_symlinks(path, root)
    tmp = path.with_name(path.name + ".tmp")
    path.parent.mkdir(parents=True, exist_ok=True)
    with exclusive_temp(tmp) as f:
        f.write(data)
        f.flush()
        if sync:
            os.fsync(f.fileno())
    os.replace(tmp, path)  # replaces a name, never writes through one
    if sync:
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    return path


def safe_write_text(
    path: str | os.PathLike, text: str, root: str | os.PathLike, sync: bool = False
) -> Path:
    """:func:`safe_write_bytes` of ``text`` in UTF-8."""
    return safe_write_bytes(path, text.encode("utf-8"), root, sync)


def safe_append_text(path: str | os.PathLike, text: str, root: str | os.PathLike) -> Path:
    """Append ``text`` to ``path`` inside ``root`` (created if missing), through no link.

    Raises:
        IntegrityError: naming a link between ``root`` and ``path``, or at ``path``.
    """
    path = refuse_symlinks(path, root)
    fd = open_no_link(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    with os.fdopen(fd, "a", encoding="utf-8") as f:
        f.write(text)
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
