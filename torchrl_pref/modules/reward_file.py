"""A learned reward on disk: the ensemble's constructor arguments, its weights, and the
normalisation a run applied, loadable in a fresh process without unpickling anything.

A reward model directory holds ``config.json`` (``format_version``, the versions of
torchrl_pref, torch and torchrl that wrote it, the constructor's arguments, the
``(offset, scale)`` of the run's rewards, the precision ``"auto"`` resolved to and the
``frame_recipe``: how the frames it was trained on were made),
``weights.pt`` (the state dict, read with ``torch.load(weights_only=True)``) and
``manifest.json`` (each file's size and SHA-256, checked before anything is read).

**Old or new, never neither.** A save writes the three files into a fresh directory
beside ``directory`` (``.<name>.tmp-XXXX``, fsynced), then swaps it in with renames: the
model it replaces becomes ``<name>.old`` until the new one is in place, then goes. A
process killed at any moment leaves the previous model or the new one: killed between
the two renames, only ``<name>.old`` is left, which :func:`load_reward_model` reads and
the next save keeps until its own model is in place. A symbolic link at ``directory``
or ``<name>.old`` is refused (the model is a directory of its own; its parent may be a
link).

**Finite, as constructed.** Weights are saved and loaded only when every tensor is
finite and has the dtype ``RewardEnsemble(**kwargs)`` constructs, and the ``(offset,
scale)`` only when finite with ``scale > 0``: a diverged (NaN) model is refused naming
the tensor, never relabelled from. Every way the files can be damaged (truncated,
emptied, a pickle, a manifest that lists no file, no ``kwargs``) raises an
:class:`~torchrl_pref.data.errors.IntegrityError` naming the file.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import warnings
from collections.abc import Mapping
from pathlib import Path

import torch

from torchrl_pref.data.formats import check_format, stamp
from torchrl_pref.data.integrity import (
    MANIFEST,
    IntegrityError,
    fsync_path,
    read_json,
    verify_manifest,
    write_manifest,
)
from torchrl_pref.modules.precision import RESOLVED, native_bf16

_FORMAT = "torchrl_pref.reward_model"

#: The classes a saved model may name (``config.json``'s ``class``), by name: each
#: registers itself where it is defined (:func:`register_model_class`), so this module
#: imports none of them.
MODEL_CLASSES: dict[str, type] = {}


def register_model_class(cls: type) -> type:
    """Lets :func:`load_reward_model` construct ``cls`` from a saved ``config.json``
    (a class decorator; ``cls(**kwargs)`` must rebuild the saved model)."""
    MODEL_CLASSES[cls.__name__] = cls
    return cls


_WEIGHTS, _CONFIG = "weights.pt", "config.json"


def previous_dir(directory: str | os.PathLike) -> Path:
    """Where a save keeps the model it replaces until the new one is in place."""
    directory = Path(directory)
    return directory.with_name(directory.name + ".old")


def _nonfinite(tensor: torch.Tensor) -> int:
    if not (tensor.is_floating_point() or tensor.is_complex()):
        return 0
    return int((~torch.isfinite(tensor.detach())).sum())


def check_weights(
    state: Mapping, constructed: Mapping, where: str, error: type[Exception] = IntegrityError
) -> None:
    """Every entry of ``state`` a tensor of the dtype ``constructed`` has, and finite.

    Raises:
        error: naming ``where`` and the entry (its dtype, or how many values are NaN/inf).
    """
    if not isinstance(state, Mapping):
        raise error(f"{where} holds a {type(state).__name__}, not a state dict of tensors.")
    for key, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise error(f"{where}: {key!r} is a {type(value).__name__}, not a tensor.")
        want = constructed.get(key)
        if want is not None and value.dtype != want.dtype:
            raise error(
                f"{where}: {key!r} is {value.dtype}, but the net is constructed with "
                f"{want.dtype}: refused (a cast would load it silently)."
            )
        bad = _nonfinite(value)
        if bad:
            raise error(
                f"{where}: {key!r} holds {bad} non-finite value(s) (NaN or inf) of "
                f"{value.numel()}: a diverged model, refused."
            )


def check_stats(stats, where: str, error: type[Exception] = IntegrityError):
    """``stats`` as ``(offset, scale)`` floats, finite with ``scale > 0`` (None stays None)."""
    if stats is None:
        return None
    try:
        offset, scale = (float(v) for v in stats)
    except (TypeError, ValueError) as err:
        raise error(f"{where}: stats must be (offset, scale), got {stats!r}.") from err
    if not (math.isfinite(offset) and math.isfinite(scale) and scale > 0):
        raise error(f"{where}: stats must be a finite (offset, scale > 0), got {stats!r}.")
    return offset, scale


def check_frame_recipe(recipe, where: str, error: type[Exception] = IntegrityError):
    """``None`` or a mapping of names to JSON scalars, with ``frame`` "before"/"after"."""
    if recipe is None:
        return None
    scalars = (str, int, float, bool, type(None))
    if not isinstance(recipe, Mapping) or not all(
        isinstance(k, str) and isinstance(v, scalars) for k, v in recipe.items()
    ):
        raise error(f"{where}: frame_recipe must map names to JSON scalars, got {recipe!r}.")
    if recipe.get("frame", "before") not in ("before", "after"):
        raise error(
            f"{where}: frame_recipe's frame must be 'before' or 'after', got {recipe['frame']!r}."
        )
    return dict(recipe)


def _constructed(cls, kwargs: dict) -> dict:
    """The state dict ``cls(**kwargs)`` starts with (the caller's RNG left as it was)."""
    with torch.random.fork_rng(devices=[]):
        return cls(**kwargs).state_dict()


def _write_new(path: Path, write) -> None:
    with open(path, "xb") as f:  # the directory is new: nothing there to follow
        write(f)
        f.flush()
        os.fsync(f.fileno())


def save_reward_model(
    ensemble, directory: str | os.PathLike, stats: tuple[float, float] | None = None
) -> Path:
    """Write ``ensemble`` (and the run's ``(offset, scale)``) as ``directory``, atomically:
    a kill at any moment leaves the model ``directory`` held before, or this one.

    Raises:
        ValueError: a weight is not finite or not of the dtype the net is constructed
            with, or ``stats`` is not a finite ``(offset, scale > 0)`` (naming which);
            nothing is written.
        IntegrityError: ``directory`` or its ``.old`` is a symbolic link.
    """
    directory = Path(directory)
    name = type(ensemble).__name__
    state = ensemble.state_dict()
    where = f"{name}.save({str(directory)!r})"
    check_weights(state, _constructed(type(ensemble), ensemble.config()), where, ValueError)
    stats = check_stats(stats, where, ValueError)
    config = {
        "format": _FORMAT,
        **stamp("reward model"),
        "class": name,
        "kwargs": ensemble.config(),
        # what "auto" chose where it was trained: a fresh process runs the same precision
        "resolved_precision": ensemble.resolved_precision(),
        "stats": None if stats is None else list(stats),
        "frame_recipe": check_frame_recipe(ensemble.frame_recipe, where, ValueError),
    }
    previous = previous_dir(directory)
    for path in (directory, previous):
        if path.is_symlink():
            raise IntegrityError(
                f"{path} is a symbolic link (to {os.readlink(path)}): refused, a reward model "
                "is written as a directory of its own (its parent may be a link)."
            )
    if directory.is_dir():  # the save replaces it whole: it must hold a model, or nothing
        others = sorted({p.name for p in directory.iterdir()} - {_CONFIG, _WEIGHTS, MANIFEST})
        if others:
            raise ValueError(
                f"{directory} holds files other than a reward model's ({', '.join(others[:5])}"
                f"{', ...' if len(others) > 5 else ''}): a save replaces the directory "
                "whole; give the model a directory of its own."
            )
    parent = directory.parent
    parent.mkdir(parents=True, exist_ok=True)
    prefix = f".{directory.name}.tmp-"
    for leftover in parent.glob(f"{prefix}*"):  # saves killed before their rename
        if leftover.is_dir() and not leftover.is_symlink():
            shutil.rmtree(leftover, ignore_errors=True)
    tmp = Path(tempfile.mkdtemp(prefix=prefix, dir=parent))  # new, so nothing to follow
    try:
        os.chmod(tmp, 0o755)  # as mkdir would (mkdtemp's is private)
        _write_new(tmp / _WEIGHTS, lambda f: torch.save(state, f))
        _write_new(tmp / _CONFIG, lambda f: f.write(json.dumps(config, indent=1).encode()))
        fsync_path(write_manifest(tmp))
        fsync_path(tmp)
        if directory.exists():  # kept until the new model is in place
            shutil.rmtree(previous, ignore_errors=True)
            os.replace(directory, previous)
        # else: none, or a save killed between its renames left `previous`: it stays
        os.replace(tmp, directory)
        fsync_path(parent)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with contextlib.suppress(FileNotFoundError):
        shutil.rmtree(previous)
    fsync_path(parent)
    return directory


def load_reward_model(
    directory: str | os.PathLike, map_location=None, precision: str | None = None
):
    """``(ensemble, stats)`` from a directory :func:`save_reward_model` wrote.

    The ensemble runs in the precision it was trained in (``"auto"``'s choice there,
    saved with it) unless ``precision`` (``"auto"``, ``"float32"``, ``"bfloat16"``)
    says otherwise; a bf16 model loaded where bf16 is emulated says so in a warning.

    A save killed between its two renames leaves only ``<directory>.old``, the model
    before it: that one is read.

    Raises:
        IntegrityError: a file is missing, damaged, not listed by the manifest, of a
            newer format, holds a non-finite weight or stats, or weights that do not fit
            the saved constructor arguments (naming the file and what differs).
    """
    directory = Path(directory)
    previous = previous_dir(directory)
    gone = not directory.exists() and not directory.is_symlink()
    if gone and previous.is_dir() and not previous.is_symlink():
        directory = previous  # a save was killed between its renames: the model before it
    verify_manifest(directory)
    listed = read_json(directory / MANIFEST)["files"]  # verify_manifest checked its shape
    for name in (_CONFIG, _WEIGHTS):
        if name not in listed:
            raise IntegrityError(
                f"{directory / MANIFEST} lists no {name}: {directory / name} is not the file "
                "that was saved (or the manifest is not the one written)."
            )
    config = read_json(directory / "config.json")
    if not isinstance(config, dict) or config.get("format") != _FORMAT:
        raise IntegrityError(f"{directory / 'config.json'} is not a torchrl_pref reward model.")
    check_format(
        directory / "config.json",
        "reward model",
        config.get("format_version"),
        config.get("versions"),
    )
    # "" for a missing class: no model class is named that, so it is unknown too
    model_class = MODEL_CLASSES.get(config.get("class", ""))
    if model_class is None:
        raise IntegrityError(
            f"{directory}: unknown reward model class {config.get('class')!r} "
            f"(known: {sorted(MODEL_CLASSES)})."
        )
    if not isinstance(config.get("kwargs"), dict):
        raise IntegrityError(
            f"{directory / 'config.json'} has no constructor arguments ('kwargs' is "
            f"{config.get('kwargs', 'missing')!r})."
        )
    kwargs = dict(config["kwargs"])
    stats = check_stats(config.get("stats"), f"{directory / 'config.json'}")
    if precision is not None:
        kwargs["precision"] = precision
    try:
        ensemble = model_class(**kwargs)
    except (TypeError, ValueError) as err:
        raise IntegrityError(
            f"{directory / 'config.json'}: bad constructor arguments ({err})."
        ) from err
    weights = directory / "weights.pt"
    try:  # tensors only; a truncated, emptied or pickled file is named, not torch's error
        state = torch.load(weights, map_location=map_location, weights_only=True)
    except Exception as err:
        raise IntegrityError(
            f"{weights} cannot be read as the model's weights ({type(err).__name__}: {err})."
        ) from err
    check_weights(state, ensemble.state_dict(), str(weights))
    try:
        ensemble.load_state_dict(state)
    except RuntimeError as err:
        raise IntegrityError(
            f"{directory / 'weights.pt'} does not fit the net {directory / 'config.json'} "
            f"describes: {err}"
        ) from err
    if map_location is not None:
        ensemble.to(map_location)
    ensemble.frame_recipe = check_frame_recipe(
        config.get("frame_recipe"), str(directory / "config.json")
    )
    saved = config.get("resolved_precision")
    if precision is None and saved is not None and ensemble.precision == "auto":
        if saved not in RESOLVED:
            raise IntegrityError(
                f"{directory / 'config.json'}: resolved_precision must be one of {RESOLVED}, "
                f"got {saved!r}."
            )
        ensemble.set_precision(saved)
    device = next(ensemble.parameters()).device
    if ensemble.resolved_precision() == "bfloat16" and not native_bf16(device):
        warnings.warn(
            f"{directory} runs in bfloat16, which {device} emulates (slow); load it "
            "with precision='float32' for speed (rewards then differ in bf16's rounding).",
            stacklevel=2,
        )
    return ensemble, stats
