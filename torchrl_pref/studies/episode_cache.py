"""Episodes rendered once, kept on disk as memory-mapped TensorDicts, appended and resumed.

The offline reward-recovery study reads the same behaviour episodes in every cell
(variant x budget x seed x teacher): rendering them is its slowest step on a CPU
(sweep-into renders ~55 frames/s here). :class:`EpisodeCache` writes each episode
once, as it ends, with its true per-step reward; a run killed while collecting
keeps every episode it finished and the next run collects only the rest.

Layout: ``directory/config.json`` (what the episodes are: domain, frame size,
behaviours, ...; a cache opened with another config is refused, naming the key),
``directory/<index:06d>/`` one episode (``TensorDict.memmap``: raw tensors + JSON
metadata, no pickle), ``directory/<index:06d>/info.json`` (behaviour, steps,
return) and ``directory/<index:06d>/manifest.json`` (size and SHA-256 of each file,
checked before the episode is first read). An episode directory is written under a
temporary name and renamed when complete, so a crash leaves whole episodes or none.
The cache directory may itself be a link (a data disk); links inside it are refused.
"""

from __future__ import annotations

import json
import os
import shutil
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from torchrl_pref.data.integrity import (
    MANIFEST,
    IntegrityError,
    read_json,
    refuse_symlinks,
    safe_write_text,
    verify_manifest,
    write_manifest,
)

_PARTIAL = ".partial-"


def episode_record(rollout: TensorDictBase) -> TensorDict:
    """One ``env.rollout`` as the study keeps it: what the reward model and its scores read.

    Entries: ``pixels`` (the frame after each action, what ``r(s')`` reads),
    ``observation``, ``action``, ``true_reward`` ``[T]``, ``goal`` ``[T]`` (the task's
    success flag where it has one, else ``terminated``), ``is_init`` ``[T]`` (True at
    the first step only), ``("next", "done")`` and, where the rollout has one,
    ``background`` (each frame's scenery, ``torchrl_pref.backgrounds``).

    Examples:
        >>> from torchrl_pref.envs import make_env
        >>> env = make_env("mountaincar", size=16, grayscale=True)
        >>> record = episode_record(env.rollout(4))
        >>> record["pixels"].shape, record["true_reward"].shape, record["is_init"].tolist()
        (torch.Size([4, 1, 16, 16]), torch.Size([4]), [True, False, False, False])
    """
    steps = rollout.batch_size
    goal = rollout["next", "terminated"].reshape(-1)
    if ("next", "success") in rollout.keys(True):
        goal = rollout["next", "success"].reshape(-1) > 0
    is_init = torch.zeros(steps[0], dtype=torch.bool)
    is_init[0] = True
    record = TensorDict(
        pixels=rollout["next", "pixels"],
        observation=rollout["next", "observation"],
        action=rollout["action"],
        true_reward=rollout["next", "reward"].reshape(-1).float(),
        goal=goal.bool(),
        is_init=is_init,
        batch_size=steps,
    )
    record["next", "done"] = rollout["next", "done"].reshape(-1)
    if ("next", "background") in rollout.keys(True):
        record["background"] = rollout["next", "background"]
    return record


class EpisodeCache:
    """A directory of episodes, each written once and read back memory-mapped.

    Args:
        directory: where the episodes live (created if missing).
        config: what the episodes are (JSON-serialisable). Stored by the first
            open; a later open with a different config raises ``ValueError``
            naming the keys that differ, so a study never mixes two datasets.

    Examples:
        >>> import tempfile, torch
        >>> from tensordict import TensorDict
        >>> cache = EpisodeCache(tempfile.mkdtemp(), {"domain": "toy", "size": 8})
        >>> episode = TensorDict(true_reward=torch.ones(5), batch_size=[5])
        >>> cache.append(episode, behaviour="random")
        >>> len(cache), cache.infos[0]["return"], cache[0]["true_reward"].sum().item()
        (1, 5.0, 5.0)
        >>> EpisodeCache(cache.directory, {"domain": "toy", "size": 16})  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: The episode cache ... was made with another config: size: 8 (on disk) != 16...
    """

    def __init__(self, directory: str | os.PathLike, config: dict | None = None) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.config = dict(config or {})
        path = refuse_symlinks(self.directory / "config.json", self.directory)
        if path.exists():
            stored = read_json(path)
            wanted = json.loads(json.dumps(self.config))  # as JSON reads it back (tuples: lists)
            if stored != wanted:
                diffs = [
                    f"{k}: {stored.get(k)!r} (on disk) != {wanted.get(k)!r}"
                    for k in sorted(set(stored) | set(wanted))
                    if stored.get(k) != wanted.get(k)
                ]
                raise ValueError(
                    f"The episode cache {self.directory} was made with another config: "
                    f"{'; '.join(diffs)}. Use another directory or delete this one."
                )
        else:  # through no link: config.json.tmp is created exclusively
            safe_write_text(path, json.dumps(self.config, indent=1, sort_keys=True), self.directory)
        for leftover in self.directory.glob(f"{_PARTIAL}*"):  # a crash mid-episode
            shutil.rmtree(refuse_symlinks(leftover, self.directory))
        self._names = sorted(p.name for p in self.directory.iterdir() if p.name.isdigit())
        expected = [f"{i:06d}" for i in range(len(self._names))]
        if self._names != expected:
            raise ValueError(
                f"The episode cache {self.directory} has a gap: episodes {self._names[:5]}... "
                f"are not numbered 0..{len(self._names) - 1}."
            )
        for name in self._names:
            refuse_symlinks(self.directory / name / "info.json", self.directory)
        self.infos = [read_json(self.directory / n / "info.json") for n in self._names]
        self._verified: set[int] = set()

    def __len__(self) -> int:
        return len(self._names)

    def append(self, episode: TensorDictBase, behaviour: str) -> None:
        """Write one episode (a TensorDict ``[T]`` with ``true_reward``), durably.

        Raises:
            KeyError: the episode has no ``true_reward``.
            ValueError: it is not one-dimensional or has no step.
        """
        if "true_reward" not in episode:
            raise KeyError(
                f"An episode needs a 'true_reward' entry; it has {list(episode.keys())}."
            )
        if episode.batch_dims != 1 or episode.batch_size[0] == 0:
            raise ValueError(
                f"An episode is a TensorDict [T] with T > 0, got {episode.batch_size}."
            )
        name = f"{len(self):06d}"
        partial = refuse_symlinks(self.directory / f"{_PARTIAL}{name}", self.directory)
        episode.memmap(partial)
        info = {
            "behaviour": behaviour,
            "steps": episode.numel(),
            "return": float(episode["true_reward"].sum()),
        }
        if "goal" in episode:
            info["goal"] = bool(episode["goal"].any())
        (partial / "info.json").write_text(json.dumps(info))
        write_manifest(partial)
        os.replace(partial, self.directory / name)
        self._verified.add(len(self._names))
        self._names.append(name)
        self.infos.append(info)

    def __getitem__(self, index: int) -> TensorDict:
        """Episode ``index``, memory-mapped (read without copying the frames)."""
        path = self.directory / self._names[index]
        if index not in self._verified:
            self._verify(path)
            self._verified.add(index)
        try:  # an episode holds tensors only: a pickled entry is refused, never unpickled
            return TensorDict.load_memmap(path, allow_pickle=False)
        except Exception as err:
            raise IntegrityError(
                f"{path} cannot be read as a cached episode ({type(err).__name__}: {err})."
            ) from err

    def _verify(self, path: Path) -> None:
        # Before mapping: a truncated memmap would be read (and regrown) as zeros.
        for child in path.rglob("*"):
            refuse_symlinks(child, self.directory)
        if not (path / MANIFEST).exists():  # cached by an older version: trusted once
            warnings.warn(
                f"{path} has no {MANIFEST} (an older version's); recording one.", stacklevel=3
            )
            write_manifest(path)
        verify_manifest(path)

    def episodes(self) -> list[TensorDict]:
        return [self[i] for i in range(len(self))]

    def fill(
        self,
        count: int,
        rollout: Callable[[int], TensorDictBase],
        behaviour_of: Callable[[int], str],
        log: Callable[[str], None] | None = print,
    ) -> None:
        """Collect episodes ``len(self) .. count - 1``: those already on disk are kept.

        Args:
            count: how many episodes the cache should hold.
            rollout: episode index -> the episode (e.g. an :func:`episode_record` of
                ``env.rollout``); seed by the index so a resumed fill draws what an
                uninterrupted one would.
            behaviour_of: episode index -> the behaviour's name (stored in its info).
            log: called with one line per episode (``None``: silent).
        """
        for index in range(len(self), count):
            episode = rollout(index)
            self.append(episode, behaviour_of(index))
            if log is not None:
                info = self.infos[-1]
                log(
                    f"episode {index + 1}/{count} ({info['behaviour']}): {info['steps']} steps, "
                    f"return {info['return']:.1f} -> {self.directory / self._names[-1]}"
                )

    def returns(self, behaviours: Sequence[str] | None = None) -> list[float]:
        """Each episode's true return (optionally only those of ``behaviours``)."""
        return [
            i["return"] for i in self.infos if behaviours is None or i["behaviour"] in behaviours
        ]
