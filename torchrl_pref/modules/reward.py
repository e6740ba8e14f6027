"""CNN reward models on pixels: one member, and the ensemble PEBBLE trains."""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Callable, Iterator, Sequence
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from torchrl_pref.modules.dedupe import unique_rows
from torchrl_pref.modules.precision import (
    PRECISIONS,
    RESOLVED,
    Precision,
    measure_precisions,
    resolve_precision,
)
from torchrl_pref.modules.reward_file import (
    load_reward_model,
    register_model_class,
    save_reward_model,
)

Encoder = Literal["nature", "drq"]
ENCODERS = ("nature", "drq")


def nature_cnn(in_channels: int) -> nn.Sequential:
    """The Nature-DQN convolutions (Mnih et al., 2015): 8x8/4, 4x4/2, 3x3/1."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, 8, stride=4),
        nn.ReLU(),
        nn.Conv2d(32, 64, 4, stride=2),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
    )


def drq_cnn(in_channels: int) -> nn.Sequential:
    """The DrQ / SAC-AE encoder convolutions: four 3x3 layers of 32 channels."""
    return nn.Sequential(
        nn.Conv2d(in_channels, 32, 3, stride=2),
        nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=1),
        nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=1),
        nn.ReLU(),
        nn.Conv2d(32, 32, 3, stride=1),
        nn.ReLU(),
        nn.Flatten(),
    )


class PixelRewardNet(nn.Module):
    """One reward network ``r(s, a)`` on pixels, tanh-bounded as in PEBBLE.

    Args:
        frame_shape: ``(C, H, W)`` of the frames it reads.
        action_dim: size of the action it also reads; 0 for a frames-only ``r(s)``.
        encoder: ``"nature"`` (Nature-DQN convolutions, the default) or ``"drq"``.
        feature_dim: width of the linear layer after the convolutions.
        hidden_dim: width of the head that also reads the action.

    Examples:
        >>> import torch
        >>> net = PixelRewardNet((3, 84, 84), action_dim=2)
        >>> r = net(torch.rand(5, 3, 84, 84), torch.zeros(5, 2))  # frames scaled to [0, 1]
        >>> r.shape
        torch.Size([5])
    """

    def __init__(
        self,
        frame_shape: Sequence[int],
        action_dim: int = 0,
        encoder: Encoder = "nature",
        feature_dim: int = 512,
        hidden_dim: int = 256,
    ) -> None:
        super().__init__()
        if len(frame_shape) != 3 or any(int(d) < 1 for d in frame_shape):
            raise ValueError(
                f"frame_shape must be (C, H, W) of sizes >= 1, got {tuple(frame_shape)}."
            )
        if action_dim < 0:
            raise ValueError(f"action_dim must be >= 0 (0: frames only), got {action_dim}.")
        if encoder not in ENCODERS:
            raise ValueError(f"Unknown encoder={encoder!r}; expected one of {ENCODERS}.")
        channels = frame_shape[0]
        convs = nature_cnn(channels) if encoder == "nature" else drq_cnn(channels)
        try:
            with torch.no_grad():
                flat = convs(torch.zeros(1, *frame_shape)).shape[-1]
        except RuntimeError as err:
            raise ValueError(
                f"frame_shape {tuple(frame_shape)} is too small for the {encoder!r} encoder "
                "(the Nature CNN needs frames of at least 36x36, DrQ 15x15)."
            ) from err
        self.frame_shape = tuple(frame_shape)
        self.action_dim = action_dim
        self.convs = convs
        self.features = nn.Sequential(nn.Linear(flat, feature_dim), nn.ReLU())
        self.head = nn.Sequential(
            nn.Linear(feature_dim + action_dim, hidden_dim),
            nn.ReLU(),
            nn.Linear(hidden_dim, 1),
            nn.Tanh(),
        )

    def forward(self, frames: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """Rewards ``[N]`` (float32) of already scaled float frames ``[N, C, H, W]``.

        Under a bf16 autocast only the convolutions and the feature layer run in bf16:
        the head runs in float32, so rewards (and the losses on them) keep the small
        differences bf16 would round away.
        """
        features = self.features(self.convs(frames))
        with torch.autocast(device_type=features.device.type, enabled=False):
            features = features.float()
            if self.action_dim:
                if action is None:
                    raise ValueError(f"this net reads an action of size {self.action_dim}.")
                features = torch.cat([features, action.float()], dim=-1)
            return self.head(features).squeeze(-1)


class StateRewardNet(nn.Module):
    """One reward network ``r(s, a)`` on state vectors: B-Pref's MLP, tanh-bounded.

    B-Pref's PEBBLE learns from states: ``layers`` hidden layers of ``hidden_dim``
    units with LeakyReLU, then one output through tanh.

    Args:
        state_dim: size of the state vector.
        action_dim: size of the action it also reads; 0 for ``r(s)``.
        hidden_dim: width of each hidden layer (B-Pref: 256).
        layers: hidden layers (B-Pref: 3).

    Examples:
        >>> import torch
        >>> net = StateRewardNet(4, action_dim=2)
        >>> net(torch.zeros(5, 4), torch.zeros(5, 2)).shape
        torch.Size([5])
    """

    def __init__(
        self, state_dim: int, action_dim: int = 0, hidden_dim: int = 256, layers: int = 3
    ) -> None:
        super().__init__()
        if state_dim < 1 or action_dim < 0 or hidden_dim < 1 or layers < 1:
            raise ValueError(
                f"state_dim, hidden_dim and layers must be >= 1 and action_dim >= 0, got "
                f"{state_dim}, {hidden_dim}, {layers} and {action_dim}."
            )
        self.action_dim = action_dim
        sizes = [state_dim + action_dim] + [hidden_dim] * layers
        body = []
        for a, b in itertools.pairwise(sizes):
            body += [nn.Linear(a, b), nn.LeakyReLU()]
        self.net = nn.Sequential(*body, nn.Linear(hidden_dim, 1), nn.Tanh())

    def forward(self, states: torch.Tensor, action: torch.Tensor | None = None) -> torch.Tensor:
        """Rewards ``[N]`` (float32) of states ``[N, D]``."""
        x = states.float()
        if self.action_dim:
            if action is None:
                raise ValueError(f"this net reads an action of size {self.action_dim}.")
            x = torch.cat([x, action.float()], dim=-1)
        return self.net(x).squeeze(-1)


@register_model_class
class RewardEnsemble(nn.Module):
    """An ensemble of pixel reward networks: ``[*B, C, H, W]`` (+ action) -> ``[*B, E]``.

    uint8 frames are scaled to ``[0, 1]`` inside; float frames are taken as they
    are. The members run one after another in a Python loop: on a 2-core CPU
    this was as fast as or faster than ``torch.func`` vmap over stacked members
    (what ``EnsembleModule`` does; ``benchmarks/reward.py``).

    Args:
        frame_shape: ``(C, H, W)`` for frames (CNN members, :class:`PixelRewardNet`),
            or ``(D,)`` for state vectors (B-Pref's MLP members, :class:`StateRewardNet`,
            read from ``observation``; computed in float32).
        action_dim: action size read beside the frames (PEBBLE's ``r(s, a)``, the
            default use); 0 leaves it out.
        num_members: ensemble size ``E`` (PEBBLE: 3).
        encoder: ``"nature"`` or ``"drq"``.
        precision: ``"auto"`` (default: the faster of the two on the device the
            ensemble runs on, :func:`~torchrl_pref.modules.precision.resolve_precision`),
            ``"bfloat16"`` (autocast for the convolutions and the feature layer; the
            parameters, the head and the rewards stay float32) or ``"float32"``.
            bf16 trained 2.7x faster than float32 on an Intel CPU with AMX and 5-20x
            slower on an AVX2-only AMD CPU (docs/reward_learning.md).
        channels_last: run the convolutions in NHWC memory format (default).
        dedupe: score each distinct (frame, action) of a call once and share its
            reward with the duplicates (:mod:`~torchrl_pref.modules.dedupe`; the
            rewards and gradients are those of the full batch). Default True.
        feature_dim: see :class:`PixelRewardNet`.
        hidden_dim: see :class:`PixelRewardNet` and :class:`StateRewardNet`.

    Examples:
        >>> import torch
        >>> states = RewardEnsemble((6,), action_dim=2, num_members=3)  # PEBBLE from states
        >>> states.input_key, states(torch.zeros(4, 10, 6), torch.zeros(4, 10, 2)).shape
        ('observation', torch.Size([4, 10, 3]))
        >>> ensemble = RewardEnsemble((3, 84, 84), action_dim=2, num_members=3)
        >>> frames = torch.randint(0, 256, (4, 10, 3, 84, 84), dtype=torch.uint8)
        >>> rewards = ensemble(frames, torch.zeros(4, 10, 2))
        >>> rewards.shape, ensemble.mean(rewards).shape
        (torch.Size([4, 10, 3]), torch.Size([4, 10]))
    """

    def __init__(
        self,
        frame_shape: Sequence[int],
        action_dim: int = 0,
        num_members: int = 3,
        encoder: Encoder = "nature",
        precision: Precision = "auto",
        channels_last: bool = True,
        feature_dim: int = 512,
        hidden_dim: int = 256,
        dedupe: bool = True,
    ) -> None:
        super().__init__()
        self._config = {
            "frame_shape": [int(d) for d in frame_shape],
            "action_dim": int(action_dim),
            "num_members": int(num_members),
            "encoder": encoder,
            "precision": precision,
            "channels_last": bool(channels_last),
            "feature_dim": int(feature_dim),
            "hidden_dim": int(hidden_dim),
            "dedupe": bool(dedupe),
        }
        if num_members < 1:
            raise ValueError(f"num_members must be >= 1, got {num_members}.")
        if precision not in PRECISIONS:
            raise ValueError(f"Unknown precision={precision!r}; expected one of {PRECISIONS}.")
        self.frame_shape = tuple(frame_shape)
        self.action_dim = action_dim
        self.precision = precision
        self.encoder = encoder
        self.channels_last = channels_last
        self.dedupe = dedupe
        # device -> the precision "auto" resolved there, kept for the ensemble's life
        self._resolved: dict[str, str] = {}
        #: how the frames it reads were made (``frame``: "before"/"after", the env's
        #: domain, size, channels, stack, renderer): set by whoever trains it, saved and
        #: loaded with it, checked by ``LearnedReward`` (None: not recorded)
        self.frame_recipe: dict | None = None
        if self._reads_states:  # MLP members, nothing to lay out
            self.members = nn.ModuleList(
                StateRewardNet(self.frame_shape[0], action_dim, hidden_dim)
                for _ in range(num_members)
            )
            self.channels_last = False
            return
        self.members = nn.ModuleList(
            PixelRewardNet(frame_shape, action_dim, encoder, feature_dim, hidden_dim)
            for _ in range(num_members)
        )
        if channels_last:
            # Module.to takes memory_format at runtime; torch's overloads omit it
            self.to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    @property
    def num_members(self) -> int:
        return len(self.members)

    @property
    def _reads_states(self) -> bool:
        """State vectors (``frame_shape=(D,)``, MLP members) rather than frames."""
        return len(self.frame_shape) == 1

    @property
    def input_key(self) -> str:
        """The entry it reads by default: ``"pixels"``, or ``"observation"`` for states."""
        return "observation" if self._reads_states else "pixels"

    def config(self) -> dict:
        """The constructor's arguments (JSON): ``RewardEnsemble(**ensemble.config())``."""
        return dict(self._config)

    def save(self, directory, stats: tuple[float, float] | None = None):
        """Write the ensemble into ``directory`` (its arguments, weights, ``frame_recipe``
        and ``stats``, the ``(offset, scale)`` its rewards were normalised with): see
        :mod:`torchrl_pref.modules.reward_file`.

        Examples:
            >>> import tempfile, torch
            >>> ensemble = RewardEnsemble((1, 36, 36), num_members=2)
            >>> path = ensemble.save(tempfile.mkdtemp(), stats=(0.5, 2.0))
            >>> loaded = RewardEnsemble.load(path)
            >>> frames = torch.zeros(4, 1, 36, 36, dtype=torch.uint8)
            >>> torch.equal(loaded(frames), ensemble(frames))
            True
        """
        return save_reward_model(self, directory, stats)

    @classmethod
    def load(cls, directory, map_location=None, precision: str | None = None) -> RewardEnsemble:
        """The ensemble :meth:`save` wrote (weights only, no pickle; a mismatched or
        newer file is refused naming what differs), in the precision it was trained in
        unless ``precision`` says otherwise."""
        return load_reward_model(directory, map_location, precision)[0]

    def _device_name(self, device: str | torch.device | None) -> str:
        """One name per device: ``"cpu"`` (also ``"cpu:0"``), ``"cuda:0"`` (also ``"cuda"``)."""
        device = next(self.parameters()).device if device is None else torch.device(device)
        if device.type == "cpu":
            return "cpu"
        if device.index is None and device.type == "cuda":
            device = torch.device("cuda", torch.cuda.current_device())
        return str(device)

    def resolved_precision(self, device: str | torch.device | None = None) -> str | None:
        """The precision the convolutions run in on ``device`` (default: the weights'),
        or None while ``"auto"`` has not been resolved there.

        Examples:
            >>> RewardEnsemble((1, 36, 36), precision="bfloat16").resolved_precision()
            'bfloat16'
            >>> RewardEnsemble((1, 36, 36)).resolved_precision() is None
            True
        """
        if self.precision != "auto":
            return self.precision
        if self._reads_states:  # small MLPs: bf16 would only round
            return "float32"
        return self._resolved.get(self._device_name(device))

    def set_precision(self, precision: str, device: str | torch.device | None = None) -> None:
        """Fix what ``"auto"`` runs in on ``device``: a resumed run's, or a saved model's.

        Examples:
            >>> ensemble = RewardEnsemble((1, 36, 36))
            >>> ensemble.set_precision("float32")
            >>> ensemble.compute_precision()
            'float32'
        """
        if precision not in RESOLVED:
            raise ValueError(f"precision must be one of {RESOLVED}, got {precision!r}.")
        if self.precision != "auto" and precision != self.precision:
            raise ValueError(
                f"this ensemble was built with precision={self.precision!r}; it cannot run "
                f"in {precision!r} (build it with precision='auto' to let it choose)."
            )
        if self.precision == "auto" and not self._reads_states:
            self._resolved[self._device_name(device)] = precision

    def resolve_precision(
        self,
        measure: Callable[[], dict[str, float]],
        key: tuple | Callable[[], tuple] = (),
        device: str | torch.device | None = None,
    ) -> str:
        """Resolve ``"auto"`` on ``device`` with ``measure`` (seconds per precision of
        the work that will run, :func:`~torchrl_pref.modules.precision.resolve_precision`);
        an explicit or already resolved precision is returned as it is."""
        resolved = self.resolved_precision(device)
        if resolved is not None:
            return resolved
        device = self._device_name(device)
        # everything the constructor decides: two nets of other sizes never share a choice
        net = tuple(sorted((k, str(v)) for k, v in self.config().items() if k != "precision"))

        def full_key() -> tuple:
            return (*net, *(key() if callable(key) else key))

        choice = resolve_precision("auto", device, measure=measure, key=full_key)
        self._resolved[device] = choice
        return choice

    @contextlib.contextmanager
    def running_in(self, precision: str) -> Iterator[None]:
        """Run in ``precision`` inside the block (to time it), whatever was resolved."""
        device = self._device_name(None)
        before = self._resolved.get(device)
        self._resolved[device] = precision
        original, self.precision = self.precision, "auto"
        try:
            yield
        finally:
            self.precision = original
            if before is None:
                del self._resolved[device]
            else:
                self._resolved[device] = before

    def compute_precision(self, device: str | torch.device | None = None) -> str:
        """The precision the convolutions run in on ``device`` (default: the weights').

        ``"auto"`` is resolved once for this ensemble and device: by
        :class:`~torchrl_pref.RewardTrainer` on its first training step, or here, on a
        first forward before any training, by timing a member's forward + backward
        (under any autograd mode, ``torch.no_grad()`` included).

        Examples:
            >>> RewardEnsemble((1, 36, 36), precision="float32").compute_precision()
            'float32'
            >>> with torch.no_grad():
            ...     RewardEnsemble((1, 36, 36)).compute_precision() in ("float32", "bfloat16")
            True
        """
        resolved = self.resolved_precision(device)
        if resolved is not None:  # every forward asks: no work where nothing is to pick
            return resolved
        device = self._device_name(device)
        extra = (torch.zeros(64, self.action_dim),) if self.action_dim else ()
        return self.resolve_precision(
            lambda: measure_precisions(
                self.members[0], self.frame_shape, extra, device, channels_last=self.channels_last
            ),
            key=("net",),
            device=device,
        )

    def _prepare(self, flat: torch.Tensor, precision: str) -> torch.Tensor:
        """``[N, C, H, W]`` frames as the convolutions read them (states: float32)."""
        if self._reads_states:
            if flat.is_floating_point() and not torch.isfinite(flat).all():
                raise ValueError("states hold non-finite values (NaN or inf): refused.")
            return flat.float()
        if self.channels_last:
            # Reorder while still uint8 (a quarter of the float bytes), then convert once.
            flat = flat.contiguous(memory_format=torch.channels_last)
        if flat.dtype == torch.uint8:
            dtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
            return flat.to(dtype).mul_(1.0 / 255.0)
        if not torch.isfinite(flat).all():
            raise ValueError("frames hold non-finite values (NaN or inf): refused, not rewarded.")
        return flat.to(torch.float32)  # float64, float16 or bfloat16: the weights' dtype

    def forward(
        self,
        frames: torch.Tensor,
        action: torch.Tensor | None = None,
        members: Sequence[int] | None = None,
    ) -> torch.Tensor:
        """Per-member rewards ``[*B, E]`` (or ``[*B, len(members)]``).

        Args:
            frames: ``[*B, C, H, W]`` uint8 (scaled by 1/255) or float (finite, computed
                in float32).
            action: ``[*B, A]``, required when ``action_dim > 0``.
            members: evaluate only these members (default: all).
        """
        dims = len(self.frame_shape)
        if frames.shape[frames.ndim - dims :] != self.frame_shape or frames.ndim < dims:
            what = "(C, H, W)" if dims == 3 else "(D,) states"
            raise ValueError(
                f"frames must end with {self.frame_shape} {what}, got {tuple(frames.shape)}."
            )
        if frames.dtype != torch.uint8 and not frames.is_floating_point():
            raise TypeError(f"frames must be uint8 or floating point, got {frames.dtype}.")
        batch = frames.shape[: frames.ndim - dims]
        if self.action_dim:
            if action is None:
                raise ValueError(
                    f"this ensemble reads an action of size {self.action_dim}; pass `action` "
                    "or build it with action_dim=0."
                )
            if action.shape != (*batch, self.action_dim):
                raise ValueError(
                    f"action must have shape {(*batch, self.action_dim)} to match frames "
                    f"{tuple(frames.shape)}, got {tuple(action.shape)}."
                )
            action = action.reshape(-1, self.action_dim)
            if action.is_floating_point() and not torch.isfinite(action).all():
                raise ValueError(
                    "action holds non-finite values (NaN or inf): refused, not rewarded."
                )
        flat = frames.reshape(-1, *self.frame_shape)
        distinct = unique_rows(flat, action) if self.dedupe and flat.shape[0] > 1 else None
        if distinct is not None:
            flat = flat[distinct[0]]
            action = None if action is None else action[distinct[0]]
        precision = self.compute_precision(frames.device)
        flat = self._prepare(flat, precision)
        indices = range(self.num_members) if members is None else members
        bf16 = precision == "bfloat16"
        with torch.autocast(device_type=flat.device.type, dtype=torch.bfloat16, enabled=bf16):
            rewards = torch.stack([self.members[i](flat, action) for i in indices], dim=-1)
        if distinct is not None:
            rewards = rewards[distinct[1]]
        return rewards.view(*batch, len(indices))

    def forward_each(
        self, frames: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Member ``e`` on its own slice ``frames[e]``: ``[E, *B, C, H, W]`` -> ``[E, *B]``.

        B-Pref trains each member on its own permutation of the labelled pairs; this
        runs those ``E`` batches at the cost of one forward per member.

        Args:
            frames: ``[E, *B, C, H, W]`` uint8 or float, slice ``e`` for member ``e``.
            action: ``[E, *B, A]``, required when ``action_dim > 0``.

        Examples:
            >>> import torch
            >>> ensemble = RewardEnsemble((1, 36, 36), num_members=2)
            >>> frames = torch.rand(2, 4, 5, 1, 36, 36)
            >>> each = ensemble.forward_each(frames)
            >>> each.shape
            torch.Size([2, 4, 5])
            >>> torch.allclose(each[1], ensemble(frames[1])[..., 1], atol=1e-2)
            True
        """
        if frames.ndim < len(self.frame_shape) + 1 or frames.shape[0] != self.num_members:
            raise ValueError(
                f"frames must have shape [E={self.num_members}, *B, C, H, W] (one slice per "
                f"member), got {tuple(frames.shape)}."
            )
        if self.action_dim and (action is None or action.shape[0] != self.num_members):
            raise ValueError(
                f"this ensemble reads an action of size {self.action_dim}: pass `action` "
                f"[E={self.num_members}, *B, {self.action_dim}]."
            )
        actions = action if self.action_dim else None  # not None when read: checked above
        outputs = [
            self(frames[e], None if actions is None else actions[e], members=[e])[..., 0]
            for e in range(self.num_members)
        ]
        return torch.stack(outputs)

    @staticmethod
    def mean(rewards: torch.Tensor) -> torch.Tensor:
        """The ensemble's reward, the mean over the last (member) dim."""
        return rewards.mean(-1)

    @staticmethod
    def std(rewards: torch.Tensor) -> torch.Tensor:
        """Disagreement between members, the std over the last (member) dim."""
        return rewards.std(-1, unbiased=False)  # 0, not NaN, for a single member


class RewardModel(TensorDictModuleBase):
    """TensorDict face of a :class:`RewardEnsemble` for TorchRL pipelines and losses.

    Reads ``pixels`` (and ``action``), writes the per-member rewards ``[*B, E]`` and
    their mean ``[*B, 1]`` (the learned RL reward). Keys may be nested
    (``("segments", "pixels")``); :class:`~torchrl_pref.PreferenceLoss` reads the
    model's ``in_keys`` inside the pairs' segments.

    Args:
        ensemble: the networks.
        pixels_key: frames entry (default: the ensemble's ``input_key``).
        action_key: action entry (ignored when the ensemble reads no action).
        member_rewards_key: where the per-member rewards go.
        reward_key: where the mean goes.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> model = RewardModel(RewardEnsemble((3, 84, 84), action_dim=1))
        >>> td = TensorDict(pixels=torch.zeros(6, 3, 84, 84, dtype=torch.uint8),
        ...                 action=torch.zeros(6, 1), batch_size=[6])
        >>> model(td)["learned_reward"].shape
        torch.Size([6, 1])
        >>> model.in_keys, model.out_keys
        (['pixels', 'action'], ['member_rewards', 'learned_reward'])
    """

    def __init__(
        self,
        ensemble: RewardEnsemble,
        pixels_key: NestedKey | None = None,
        action_key: NestedKey = "action",
        member_rewards_key: NestedKey = "member_rewards",
        reward_key: NestedKey = "learned_reward",
    ) -> None:
        super().__init__()
        if not isinstance(ensemble, RewardEnsemble):
            raise TypeError(f"ensemble must be a RewardEnsemble, got {type(ensemble).__name__}.")
        self.ensemble = ensemble
        pixels_key = ensemble.input_key if pixels_key is None else pixels_key
        self.pixels_key, self.action_key = pixels_key, action_key
        self.member_rewards_key, self.reward_key = member_rewards_key, reward_key
        in_keys = [pixels_key] + ([action_key] if ensemble.action_dim else [])
        # tensordict annotates keys as str | tuple[str], too narrow for nested keys
        self.in_keys = in_keys  # type: ignore[assignment]
        self.out_keys = [member_rewards_key, reward_key]  # type: ignore[list-item]

    @property
    def num_members(self) -> int:
        return self.ensemble.num_members

    @property
    def reads_action(self) -> bool:
        return bool(self.ensemble.action_dim)

    def _inputs(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor | None]:
        frames = tensordict.get(self.pixels_key, None)
        if frames is None:
            raise KeyError(f"the reward model reads '{self.pixels_key}'; it is missing.")
        action = None
        if self.reads_action:
            action = tensordict.get(self.action_key, None)
            if action is None:
                raise KeyError(
                    f"the reward model reads actions but '{self.action_key}' is missing "
                    "(build the ensemble with action_dim=0 for a frames-only reward)."
                )
        return frames, action

    def forward(self, tensordict: TensorDictBase, each_member: bool = False) -> TensorDictBase:
        """Writes the rewards; with ``each_member`` the leading batch dim is the member's.

        ``each_member=True`` reads a tensordict ``[E, *B]`` whose slice ``e`` belongs to
        member ``e`` (B-Pref's per-member batches) and writes only
        ``member_rewards [E, *B]``.
        """
        frames, action = self._inputs(tensordict)
        if each_member:
            tensordict.set(self.member_rewards_key, self.ensemble.forward_each(frames, action))
            return tensordict
        rewards = self.ensemble(frames, action)
        tensordict.set(self.member_rewards_key, rewards)
        tensordict.set(self.reward_key, self.ensemble.mean(rewards).unsqueeze(-1))
        return tensordict
