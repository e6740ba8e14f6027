"""A learned reward on disk: the ensemble's constructor arguments, its weights, and the
normalisation a run applied, loadable in a fresh process without unpickling anything.

A reward model directory holds ``config.json`` (``format_version``, the versions of
torchrl_pref, torch and torchrl that wrote it, the constructor's arguments, the
``(offset, scale)`` of the run's rewards and the precision ``"auto"`` resolved to),
``weights.pt`` (the state dict, read with ``torch.load(weights_only=True)``) and
``manifest.json`` (each file's size and SHA-256, checked before anything is read).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

import torch

from torchrl_pref.data.formats import check_format, stamp
from torchrl_pref.data.integrity import IntegrityError, read_json, verify_manifest, write_manifest
from torchrl_pref.modules.precision import RESOLVED, native_bf16

_FORMAT = "torchrl_pref.reward_model"


def save_reward_model(
    ensemble, directory: str | os.PathLike, stats: tuple[float, float] | None = None
) -> Path:
    """Write ``ensemble`` (and the run's ``(offset, scale)``) into ``directory``."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    torch.save(ensemble.state_dict(), directory / "weights.pt")
    config = {
        "format": _FORMAT,
        **stamp("reward model"),
        "class": type(ensemble).__name__,
        "kwargs": ensemble.config(),
        # what "auto" chose where it was trained: a fresh process runs the same precision
        "resolved_precision": ensemble.resolved_precision(),
        "stats": None if stats is None else [float(stats[0]), float(stats[1])],
    }
    (directory / "config.json").write_text(json.dumps(config, indent=1))
    write_manifest(directory)
    return directory


def load_reward_model(
    directory: str | os.PathLike, map_location=None, precision: str | None = None
):
    """``(ensemble, stats)`` from a directory :func:`save_reward_model` wrote.

    The ensemble runs in the precision it was trained in (``"auto"``'s choice there,
    saved with it) unless ``precision`` (``"auto"``, ``"float32"``, ``"bfloat16"``)
    says otherwise; a bf16 model loaded where bf16 is emulated says so in a warning.

    Raises:
        IntegrityError: a file is missing, damaged, of a newer format, or holds weights
            that do not fit the saved constructor arguments (naming what differs).
    """
    from torchrl_pref.modules.reward import RewardEnsemble

    directory = Path(directory)
    verify_manifest(directory)
    config = read_json(directory / "config.json")
    if not isinstance(config, dict) or config.get("format") != _FORMAT:
        raise IntegrityError(f"{directory / 'config.json'} is not a torchrl_pref reward model.")
    check_format(
        directory / "config.json",
        "reward model",
        config.get("format_version"),
        config.get("versions"),
    )
    if config.get("class") != RewardEnsemble.__name__:
        raise IntegrityError(f"{directory}: unknown reward model class {config.get('class')!r}.")
    kwargs = dict(config["kwargs"]) if isinstance(config.get("kwargs"), dict) else {}
    if precision is not None:
        kwargs["precision"] = precision
    try:
        ensemble = RewardEnsemble(**kwargs)
    except (TypeError, ValueError) as err:
        raise IntegrityError(
            f"{directory / 'config.json'}: bad constructor arguments ({err})."
        ) from err
    state = torch.load(directory / "weights.pt", map_location=map_location, weights_only=True)
    try:
        ensemble.load_state_dict(state)
    except RuntimeError as err:
        raise IntegrityError(
            f"{directory / 'weights.pt'} does not fit the net {directory / 'config.json'} "
            f"describes: {err}"
        ) from err
    if map_location is not None:
        ensemble.to(map_location)
    saved = config.get("resolved_precision")
    if precision is None and saved is not None and ensemble.precision == "auto":
        if saved not in RESOLVED:
            raise IntegrityError(
                f"{directory / 'config.json'}: resolved_precision must be one of {RESOLVED}, "
                f"got {saved!r}."
            )
        ensemble.set_precision(saved)
        device = next(ensemble.parameters()).device
        if saved == "bfloat16" and not native_bf16(device):
            warnings.warn(
                f"{directory} was trained in bfloat16, which {device} emulates (slow); "
                "load it with precision='float32' for speed (rewards then differ in "
                "bf16's rounding).",
                stacklevel=2,
            )
    stats = config.get("stats")
    return ensemble, None if stats is None else (float(stats[0]), float(stats[1]))
