"""The version of every file format the package writes, and the check on opening one.

Every file the package writes carries ``format_version`` and the versions of
torchrl_pref, torch and torchrl that wrote it (JSON files) or SQLite's
``user_version`` (the label database). A file of a newer format than this
torchrl_pref reads is refused naming both versions; older formats are migrated by
version (docs/formats.md lists each format and its history).
"""

from __future__ import annotations

import functools
from importlib import metadata
from pathlib import Path

import torch

from torchrl_pref.data.errors import IntegrityError

#: The current format of each kind of file (docs/formats.md).
FORMAT_VERSIONS = {
    "preference buffer": 2,  # 1: torchrl_pref 0.1.0 (no data id, sizes, digests)
    "ring index": 1,
    "manifest": 1,
    "label database": 1,  # SQLite user_version; 0: before sessions (migrated)
    "query round digest": 2,  # 2: rounds saved key by key (any key order reads back)
    "reward model": 1,
}


@functools.cache  # a metadata lookup; stamped on every buffer commit and checkpoint
def _installed_versions() -> tuple[tuple[str, str], ...]:
    return (
        ("torchrl_pref", metadata.version("torchrl-pref")),
        ("torch", torch.__version__),
        ("torchrl", metadata.version("torchrl")),
    )


def versions() -> dict[str, str]:
    """The versions of torchrl_pref, torch and torchrl, written beside every format version."""
    return dict(_installed_versions())


def stamp(kind: str) -> dict:
    """What a JSON file of ``kind`` carries: ``{"format_version": ..., "versions": ...}``.

    Examples:
        >>> stamp("ring index")["format_version"]
        1
    """
    return {"format_version": FORMAT_VERSIONS[kind], "versions": versions()}


def check_format(path: str | Path, kind: str, found: object, written_by: object = None) -> int:
    """``found`` if this torchrl_pref reads it; an :class:`IntegrityError` otherwise.

    Examples:
        >>> check_format("meta.json", "preference buffer", 2)
        2
        >>> check_format("meta.json", "preference buffer", 9, {"torchrl_pref": "9.0"})
        ... # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        torchrl_pref.data.errors.IntegrityError: meta.json is a preference buffer of format 9 ...
    """
    current = FORMAT_VERSIONS[kind]
    if not isinstance(found, int) or isinstance(found, bool) or found < 0:
        raise IntegrityError(f"{path} has no valid format_version ({found!r}) for a {kind}.")
    if found > current:
        writer = written_by.get("torchrl_pref", "?") if isinstance(written_by, dict) else "?"
        raise IntegrityError(
            f"{path} is a {kind} of format {found} (written by torchrl_pref {writer}); this "
            f"torchrl_pref ({versions()['torchrl_pref']}) reads formats up to {current}: "
            "upgrade torchrl_pref to open it."
        )
    return found
