"""RunCheckpoints: a run's checkpoints, verified on resume, that cost what the data costs.

A run directory holds ``checkpoint`` and the one before it, ``checkpoint.old``.
Each is small: ``state.pt`` (state dicts, counters, RNG states: tensors and plain
containers only, read with ``torch.load(weights_only=True)``), the index of the
replay buffer's and the trajectory store's steps, and ``manifest.json`` (size and
SHA-256 of every file, written last). The steps themselves are written once, as
segments under ``stores/`` (:class:`~torchrl_pref.RingCheckpointer`): a periodic
checkpoint writes the steps collected since the previous one, not the stores'
capacity, and the disk never holds two copies of them.

On resume the newest checkpoint whose files all verify (the segments it names
included) is loaded; falling back to the previous one is said, and when none
verifies an :class:`~torchrl_pref.data.integrity.IntegrityError` lists each fault.
The preference labels are not part of a checkpoint: the
:class:`~torchrl_pref.PreferenceBuffer` commits every label to disk as it comes.
"""

from __future__ import annotations

import logging
import os
import pickle
import random
import shutil
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import cast

import numpy as np
import torch
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer

from torchrl_pref.data import RingCheckpointer, TrajectoryStore
from torchrl_pref.data.integrity import (
    MANIFEST,
    IntegrityError,
    refuse_symlinks,
    verify_manifest,
    write_manifest,
)

_log = logging.getLogger(__name__)

#: A run's checkpoint directories, newest first.
CHECKPOINTS = ("checkpoint", "checkpoint.old")


class RunCheckpoints:
    """Save and resume a run: state dicts, the replay buffer and the trajectory store.

    The replay buffer and the store are rings of the same ``capacity`` receiving
    the same steps (see :func:`~torchrl_pref.relabel`); ``replay_buffer_mutable``
    names the buffer's entries rewritten in place, saved whole each time.

    Args:
        run_dir: the run's directory.
        capacity: slots of the replay buffer and of the trajectory store.
        replay_buffer_mutable: entries of the replay buffer that relabelling rewrites.

    Examples:
        >>> import tempfile
        >>> import torch
        >>> from pathlib import Path
        >>> from tensordict import TensorDict
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl_pref import TrajectoryStore
        >>> def stores():
        ...     return TensorDictReplayBuffer(storage=LazyTensorStorage(50)), TrajectoryStore(50)
        >>> tmp = tempfile.TemporaryDirectory()
        >>> run = Path(tmp.name)
        >>> rb, store = stores()
        >>> steps = TensorDict({"pixels": torch.zeros(30, 1, 8, 8, dtype=torch.uint8),
        ...                     ("next", "reward"): torch.zeros(30, 1)}, batch_size=[30])
        >>> _ = rb.extend(steps.exclude("pixels")); store.extend(steps.select("pixels"))
        >>> RunCheckpoints(run, capacity=50).save({"frames": 30}, rb, store)
        >>> rb, store = stores()
        >>> RunCheckpoints(run, capacity=50).load(rb, store)
        {'frames': 30}
        >>> len(rb), rb.write_count, store.num_written
        (30, 30, 30)
        >>> tmp.cleanup()
    """

    def __init__(
        self,
        run_dir: str | os.PathLike,
        capacity: int,
        replay_buffer_mutable: Iterable[NestedKey] = (("next", "reward"),),
    ) -> None:
        self.run_dir = Path(run_dir)
        self.capacity = capacity
        stores = self.run_dir / "stores"
        self.rings = {
            "replay_buffer": RingCheckpointer(
                stores / "replay_buffer",
                capacity,
                mutable_keys=replay_buffer_mutable,
                root=self.run_dir,
            ),
            "trajectories": RingCheckpointer(stores / "trajectories", capacity, root=self.run_dir),
        }
        self._newest_is_bad = False  # set when resuming fell back past it

    def exists(self) -> bool:
        """Whether the run has a checkpoint to resume from (verified or not)."""
        return any((self.run_dir / name / "state.pt").exists() for name in CHECKPOINTS)

    def save(self, state: dict, replay_buffer: ReplayBuffer, store: TrajectoryStore) -> None:
        """Write ``checkpoint`` atomically, keeping the previous one as ``checkpoint.old``.

        Args:
            state: tensors and plain containers (state dicts, counters, RNG states).
            replay_buffer: a round-robin buffer of ``capacity`` slots.
            store: the trajectory store, written in step with the buffer.
        """
        if "trajectory_store" in state:
            raise ValueError("state must not hold 'trajectory_store': the checkpoint adds it.")
        run = self.run_dir
        tmp, final, old = (refuse_symlinks(run / n, run) for n in ("checkpoint.tmp", *CHECKPOINTS))
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        torch.save({**state, "trajectory_store": store.state_dict()}, tmp / "state.pt")
        self.rings["replay_buffer"].save(
            replay_buffer.storage, replay_buffer.write_count, tmp / "replay_buffer"
        )
        self.rings["trajectories"].save(store.storage, store.num_written, tmp / "trajectories")
        write_manifest(tmp)
        if self._newest_is_bad:  # the one resumed from stays the previous one
            shutil.rmtree(final, ignore_errors=True)
            self._newest_is_bad = False
        elif final.exists():
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
        os.replace(tmp, final)
        for name, ring in self.rings.items():
            ring.prune([final / name, old / name])

    def _verify(self, path: Path, trust_legacy: bool) -> bool:
        """Whether ``path`` verifies; False for a checkpoint of torchrl_pref 0.1.0, which
        dumped the stores whole and had no ring indexes (only its manifest is checked).

        TorchRL reads such dumps by unpickling their metadata, so they are refused
        unless ``trust_legacy``: a crafted one would run code.
        """
        legacy = (path / "trajectories" / "meta.pt").exists()
        if legacy and not trust_legacy:
            raise IntegrityError(
                f"{path} is a checkpoint of torchrl_pref 0.1.0 (stores dumped whole), which "
                "TorchRL can only read by unpickling, so it could run code: refused. If you "
                "wrote it yourself, resume once with trust_legacy=True (the recipe's "
                "checkpoint.trust_legacy=true); the next checkpoint is in the current layout."
            )
        if legacy and not (path / MANIFEST).exists():  # written before manifests, too
            warnings.warn(f"{path} has no manifest: resuming from it unverified.", stacklevel=3)
        else:
            verify_manifest(path)
        if legacy:
            return False
        for name, ring in self.rings.items():
            ring.verify(path / name)
        return True

    def load(
        self, replay_buffer: ReplayBuffer, store: TrajectoryStore, trust_legacy: bool = False
    ) -> dict:
        """Fill an empty buffer and store from the newest checkpoint that verifies.

        Args:
            replay_buffer: the empty SAC buffer.
            store: the empty trajectory store.
            trust_legacy: also read a checkpoint of torchrl_pref 0.1.0, whose stores
                TorchRL unpickles (only for a directory you wrote yourself).

        Returns:
            The ``state`` saved.

        Raises:
            IntegrityError: when no checkpoint verifies (each one's fault is listed).
            RuntimeError: when ``state.pt`` holds more than tensors and plain containers.
            FileNotFoundError: when the run has no checkpoint.
        """
        faults = []
        for name in CHECKPOINTS:
            path = self.run_dir / name
            if not path.is_dir() and not path.is_symlink():
                continue
            try:
                refuse_symlinks(path, self.run_dir)
                indexed = self._verify(path, trust_legacy)
            except IntegrityError as err:
                faults.append(str(err))
                warnings.warn(f"not resuming from {path}: {err}", stacklevel=2)
                continue
            if faults:
                _log.warning(
                    "resuming from the previous checkpoint, %s, as the newest failed: %s",
                    path,
                    faults[0],
                )
                self._newest_is_bad = True
            state = _load_state(path / "state.pt")
            if indexed:
                written = self.rings["replay_buffer"].load(
                    replay_buffer.storage, path / "replay_buffer", verify=False
                )
                replay_buffer.writer.load_state_dict(
                    {"_cursor": written % self.capacity, "_write_count": written}
                )
                self.rings["trajectories"].load(store.storage, path / "trajectories", verify=False)
                store.load_state_dict(state.pop("trajectory_store"))
            else:
                replay_buffer.loads(path / "replay_buffer")
                store.loads(path / "trajectories")
            return state
        if faults:
            raise IntegrityError(f"no checkpoint of {self.run_dir} verifies: " + "; ".join(faults))
        raise FileNotFoundError(f"no checkpoint to resume from in {self.run_dir}.")


def _load_state(path: Path) -> dict:
    # tensors and plain containers only: a crafted pickle cannot run code here
    try:
        return torch.load(path, weights_only=True)
    except pickle.UnpicklingError as err:
        raise RuntimeError(
            f"refused to resume from {path}: it holds objects other than tensors and plain "
            "containers, which torch.load(weights_only=True) will not unpickle (a checkpoint "
            "torchrl_pref wrote never does)."
        ) from err


def rng_state() -> dict:
    """Every RNG's state as tensors and plain numbers (``torch.load(weights_only=True)``)."""
    # legacy=True (the default) gives the tuple for the global MT19937; numpy's stub
    # picks the dict overload when the argument is left out
    state = cast(
        tuple[str, np.ndarray, int, int, float],
        np.random.get_state(),  # noqa: NPY002  (envs draw)
    )
    kind, keys, pos, has_gauss, cached = state
    version, internal, gauss = random.getstate()
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "kind": kind,
            "keys": torch.from_numpy(keys.astype(np.int64)),
            "pos": int(pos),
            "has_gauss": int(has_gauss),
            "cached_gaussian": float(cached),
        },
        "python": {"version": version, "internal": list(internal), "gauss": gauss},
    }


def set_rng_state(state: dict) -> None:
    """Restore what :func:`rng_state` saved."""
    torch.set_rng_state(state["torch"])
    numpy = state["numpy"]
    np.random.set_state(  # noqa: NPY002
        (
            numpy["kind"],
            numpy["keys"].numpy().astype(np.uint32),
            numpy["pos"],
            numpy["has_gauss"],
            numpy["cached_gaussian"],
        )
    )
    python = state["python"]
    random.setstate((python["version"], tuple(python["internal"]), python["gauss"]))
