"""MotionMaskAugment: the state augmentation of Verma & Kambhampati (2023)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Literal, cast

import torch
from tensordict import TensorDictBase, unravel_key
from tensordict.utils import NestedKey
from torchrl.data import Binary, Composite, TensorSpec
from torchrl.envs.transforms import Transform

from torchrl_pref.transforms._motion_kernels import (
    BACKENDS,
    Plan,
    augment_frames,
    default_kernel_size,
)
from torchrl_pref.transforms.perturbations import (
    REGIONS,
    GaussianBlur,
    Perturbation,
    blurs,
    check_perturbations,
    describe,
    draw_parameters,
    needs_pointwise,
)

Region = Literal["moving", "static"]
FIRST_FRAMES = ("keep", "static")

DEFAULT_SIGMAS = (1.0, 2.0)


class MotionMaskAugment(Transform):
    """Blurs the pixels that moved between consecutive frames, one copy per sigma.

    For a frame ``I_t`` and its predecessor ``I_{t-1}`` of the same episode the
    motion mask is ``M = 1`` where any channel differs by more than
    ``threshold``, and each augmented frame is

    * ``region="moving"`` (the paper's equation): ``I * (1 - M) + G(I, sigma) * M``,
    * ``region="static"`` (the paper's prose, perturbing the unchanged "style"
      pixels): ``I * M + G(I, sigma) * (1 - M)``,

    with ``G`` a per-channel Gaussian blur (reflect-101 border, as OpenCV's
    default). The first frame of an episode has no predecessor: its mask is empty
    and it is copied unchanged, for either region (the paper's ``tau_g`` keeps
    ``s_0``).

    Beyond the paper, ``perturbations`` gives each region its own sequence of
    :class:`~torchrl_pref.transforms.perturbations.GaussianBlur`,
    :class:`~torchrl_pref.transforms.perturbations.ColourJitter` and
    :class:`~torchrl_pref.transforms.perturbations.RandomOverlay` (applied in that
    order, on the same fused kernel): a blur keeps colour and low frequencies, a
    jitter or an overlay of the static pixels removes what a blur leaves. The
    motion mask stays the paper's. Jitter and overlay draw from torch's global RNG,
    per frame and copy.

    ``first_frame="static"`` departs from the paper's ``s_0``: a frame without
    predecessor (a segment's first) has an empty mask, so it is all static and gets
    the static region's perturbations. A cue in the scenery is then perturbed in
    every frame of an augmented segment; with ``"keep"`` it stays readable in the
    first, which lets a reward model separate the augmented pairs by the cue alone.

    The transform works on three layouts:

    * **segments** (``time_dim`` an int, the default ``-1``): a tensordict with
      batch ``[*B, T]`` whose ``in_key`` holds ``[*B, T, C, H, W]``. Frame ``t``
      is diffed with frame ``t - 1``; frame 0, any frame flagged by ``init_key``
      and any frame whose predecessor is flagged by ``done_key`` start a new
      episode. Writes ``out_key`` ``[*B, T, K, C, H, W]``.
    * **transitions** (``time_dim=None``): ``("next", in_key)`` is diffed with
      ``in_key`` and ``("next", out_key)`` is written, e.g. on transition
      samples from a replay buffer.
    * **inside an environment** (``TransformedEnv``): each step diffs the new
      frame with the previous one; on reset the frame is copied, so a rollout's
      ``out_key`` equals the segment layout applied to its ``in_key``.

    Frame-stacked pixels (``C = stack * channels``) are handled like any other
    channel layout: every channel is blurred and the mask is the union over
    channels. Frames must be channels-first (a channels-last layout is refused),
    float frames finite; float64 frames are computed in float64 (by the PyTorch
    backend), uint8 and float32 ones by the fused CPU kernel.

    Args:
        sigmas: blur standard deviations in pixels, one augmented copy each
            (``K = len(sigmas)``). Defaults to ``(1.0, 2.0)``: on 84x84 frames
            this softens the edges of moving objects without erasing them (a
            sigma of 3 spreads a 10-pixel car over a 19-pixel kernel).
        in_keys: pixel entries to augment. Defaults to ``["pixels"]``.
        out_keys: where the copies are written. Defaults to ``in_key + "_aug"``.
        mask_key: if given, the boolean mask ``[..., 1, H, W]`` is written there
            (one ``in_key`` only).
        threshold: a pixel moved where any channel differs by more than this,
            in the image's own units (uint8 levels or float units). Defaults to
            0, the paper's exact inequality.
        region: ``"moving"`` (the default) or ``"static"``: the region the paper's
            blur acts on. Shorthand for ``perturbations={region: [GaussianBlur()]}``.
        perturbations: ``{"moving" | "static": [perturbation, ...]}``, what each
            region gets, instead of ``region`` (e.g. ``{"static": [GaussianBlur(),
            ColourJitter()]}``). A region left out is copied.
        kernel_size: odd kernel size, one for all sigmas or one per sigma.
            Defaults to ``2 * ceil(3 * sigma) + 1``.
        time_dim: the batch dimension that is time in the segment layout, or
            ``None`` for the transition layout. Defaults to ``-1``.
        init_key: boolean entry marking the first step of an episode (as
            written by :class:`~torchrl.envs.InitTracker`); ignored if absent.
        done_key: boolean entry marking the last step of an episode; ignored if
            absent. Defaults to ``("next", "done")``.
        backend: ``"auto"`` (a fused Numba kernel on CPU, PyTorch elsewhere),
            ``"numba"`` or ``"torch"``.
        first_frame: ``"keep"`` (the paper: a frame without predecessor is copied)
            or ``"static"`` (it is all static region), see above.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from torchrl_pref import MotionMaskAugment
        >>> frames = torch.zeros(4, 10, 3, 84, 84, dtype=torch.uint8)
        >>> frames[..., 20:30, 20:30] = 255  # a square...
        >>> frames[:, 5:, ..., 20:30, 20:30] = 0
        >>> frames[:, 5:, ..., 25:35, 25:35] = 255  # ...that moves at step 5
        >>> segment = TensorDict(pixels=frames, batch_size=[4, 10])
        >>> aug = MotionMaskAugment(sigmas=(1.0, 2.0), mask_key="motion_mask")
        >>> segment = aug(segment)
        >>> segment["pixels_aug"].shape
        torch.Size([4, 10, 2, 3, 84, 84])
        >>> segment["motion_mask"][:, 5].any().item(), segment["motion_mask"][:, 4].any().item()
        (True, False)
        >>> bool((segment["pixels_aug"][:, 0] == frames[:, 0, None]).all())
        True

        The static pixels jittered and overlaid with other frames of the batch:

        >>> from torchrl_pref.transforms.perturbations import ColourJitter, RandomOverlay
        >>> aug = MotionMaskAugment(
        ...     perturbations={"static": [ColourJitter(), RandomOverlay(alpha=0.5)]})
        >>> out = aug(TensorDict(pixels=frames, batch_size=[4, 10]))["pixels_aug"]
        >>> bool((out[:, 1:, :, :, :5, :5] != frames[:, 1:, None, :, :5, :5]).any())
        True
    """

    def __init__(
        self,
        sigmas: Sequence[float] = DEFAULT_SIGMAS,
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        mask_key: NestedKey | None = None,
        threshold: float = 0.0,
        region: Region | None = None,
        perturbations: Mapping[Region, Sequence[Perturbation]] | None = None,
        kernel_size: int | Sequence[int] | None = None,
        time_dim: int | None = -1,
        init_key: NestedKey = "is_init",
        done_key: NestedKey = ("next", "done"),
        backend: Literal["auto", "numba", "torch"] = "auto",
        first_frame: Literal["keep", "static"] = "keep",
    ) -> None:
        if in_keys is None:
            in_keys = ["pixels"]
        in_keys = [unravel_key(k) for k in _as_list(in_keys)]
        if out_keys is None:
            out_keys = [_suffixed(k, "_aug") for k in in_keys]
        out_keys = [unravel_key(k) for k in _as_list(out_keys)]
        if len(in_keys) != len(out_keys):
            raise ValueError(
                f"in_keys {in_keys} and out_keys {out_keys} must have the same length."
            )
        clashes = [k for k in out_keys if k in in_keys]
        if clashes:
            raise ValueError(
                f"out_keys {clashes} overwrite in_keys: the next frame's mask needs the "
                "un-augmented frame, so write the copies to another key."
            )
        if mask_key is not None and len(in_keys) != 1:
            raise ValueError(f"mask_key needs exactly one in_key, got in_keys={in_keys}.")
        if len(set(out_keys)) != len(out_keys):
            raise ValueError(f"out_keys {out_keys} repeat a key: each copy needs its own.")
        if mask_key is not None and unravel_key(mask_key) in (*in_keys, *out_keys):
            raise ValueError(
                f"mask_key={mask_key!r} is also an in_key or out_key: the mask would replace "
                "the frames or their copies; give it a key of its own."
            )
        super().__init__(in_keys=in_keys, out_keys=out_keys)
        self.sigmas = _check_sigmas(sigmas)
        self.kernel_sizes = _check_kernel_sizes(kernel_size, self.sigmas)
        if region is not None and perturbations is not None:
            raise ValueError(
                f"region={region!r} and perturbations={perturbations!r}: give one (region is "
                "shorthand for perturbations={region: [GaussianBlur()]})."
            )
        if perturbations is None:
            region = "moving" if region is None else region
            if region not in REGIONS:
                raise ValueError(f"Unknown region={region!r}; expected one of {REGIONS}.")
            perturbations = {region: (GaussianBlur(),)}
        # Mapping's key type is invariant: a Mapping[Region, ...] is a Mapping[str, ...]
        chains = cast(Mapping[str, Sequence[Perturbation]], perturbations)
        self.perturbations = check_perturbations(chains)
        # what each region gets, (moving, static): fixed once the chains are checked
        self._blur, self._pointwise = blurs(self.perturbations), needs_pointwise(self.perturbations)
        if not (
            isinstance(threshold, (int, float)) and math.isfinite(threshold) and threshold >= 0
        ):
            raise ValueError(f"threshold must be a finite number >= 0, got {threshold!r}.")
        if first_frame not in FIRST_FRAMES:
            raise ValueError(
                f"Unknown first_frame={first_frame!r}; expected one of {FIRST_FRAMES}."
            )
        if backend not in BACKENDS:
            raise ValueError(f"Unknown backend={backend!r}; expected one of {BACKENDS}.")
        if time_dim is not None and not isinstance(time_dim, int):
            raise TypeError(f"time_dim must be an int or None, got {time_dim!r}.")
        self.region = region  # None: perturbations says what each region gets
        self.threshold = float(threshold)
        self.time_dim = time_dim
        self.mask_key = None if mask_key is None else unravel_key(mask_key)
        self.init_key = unravel_key(init_key)
        self.done_key = unravel_key(done_key)
        self.backend = backend
        self.first_frame = first_frame

    @property
    def num_copies(self) -> int:
        """K, the number of augmented copies (one per sigma)."""
        return len(self.sigmas)

    # ------------------------------------------------------------------ core
    def _augment(
        self, key: NestedKey, cur: torch.Tensor, ref: torch.Tensor, ref_idx: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Augments flattened frames ``[N, C, H, W]`` given predecessor indices."""
        height, width = cur.shape[-2:]
        largest = max(self.kernel_sizes) // 2
        if largest >= min(height, width):
            raise ValueError(
                f"'{key}': kernel size {max(self.kernel_sizes)} needs frames of at least "
                f"{largest + 1}x{largest + 1} for a reflect-101 border, got {height}x{width}."
            )
        return augment_frames(
            cur,
            ref,
            ref_idx,
            self.sigmas,
            self.kernel_sizes,
            self.threshold,
            self._plan(cur),
            want_mask=self.mask_key is not None,
            backend=self.backend,
        )

    def _plan(self, frames: torch.Tensor) -> Plan:
        # without jitter or overlay the draws are the identity and take no random numbers
        parameters = draw_parameters(self.perturbations, frames, self.num_copies)
        return Plan(self._blur, self._pointwise, parameters, self.first_frame == "static")

    def _augment_pair(
        self, key: NestedKey, current: torch.Tensor, previous: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Augments ``current [*B, C, H, W]`` against ``previous`` (None: first frames)."""
        batch = current.shape[:-3]
        cur = current.reshape(-1, *current.shape[-3:])
        if previous is None:
            ref, ref_idx = cur, torch.full((cur.shape[0],), -1, dtype=torch.int64)
        else:
            ref = previous.reshape(-1, *previous.shape[-3:])
            ref_idx = torch.arange(cur.shape[0], dtype=torch.int64)
        out, mask = self._augment(key, cur, ref, ref_idx)
        out = out.view(*batch, *out.shape[1:])
        return out, (None if mask is None else mask.view(*batch, *mask.shape[1:]))

    def _write(self, td: TensorDictBase, out_key, mask, out) -> None:
        td.set(out_key, out)
        if self.mask_key is not None:
            td.set(self._mask_out_key(out_key), mask)

    def _mask_out_key(self, out_key: NestedKey) -> NestedKey:
        assert self.mask_key is not None  # _write asks only when there is a mask to write
        if isinstance(out_key, tuple) and out_key[0] == "next":
            return unravel_key(("next", self.mask_key))
        return self.mask_key

    # ----------------------------------------------------------- env hooks
    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            frames = self._get_frames(tensordict_reset, in_key, tensordict_reset.batch_dims)
            if frames is None:
                continue
            out, mask = self._augment_pair(in_key, frames, None)
            self._write(tensordict_reset, out_key, mask, out)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            self._augment_transition(
                next_tensordict, in_key, tensordict, in_key, next_tensordict, out_key
            )
        return next_tensordict

    def _augment_transition(
        self, current_td, current_key, previous_td, previous_key, out_td, out_key
    ) -> None:
        """Diffs ``current_td[current_key]`` with ``previous_td[previous_key]`` into ``out_td``."""
        current = self._get_frames(current_td, current_key, current_td.batch_dims)
        if current is None:
            return
        previous = self._get_frames(previous_td, previous_key, previous_td.batch_dims)
        if previous is None:
            raise KeyError(
                f"{type(self).__name__}: '{current_key}' needs its previous frame "
                f"'{previous_key}' to compute the motion mask; it is missing."
            )
        out, mask = self._augment_pair(current_key, current, previous)
        self._write(out_td, out_key, mask, out)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        # Only _step has the previous frame; a bare _call cannot compute a mask.
        raise RuntimeError(
            f"{type(self).__name__} needs the previous frame: use it inside a TransformedEnv "
            "(step/reset) or call it on a segment or transition tensordict."
        )

    # ------------------------------------------------------- offline use
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.time_dim is None:
            return self._forward_transitions(tensordict)
        return self._forward_segments(tensordict)

    def _forward_transitions(self, tensordict: TensorDictBase) -> TensorDictBase:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            self._augment_transition(
                tensordict,
                unravel_key(("next", in_key)),
                tensordict,
                in_key,
                tensordict,
                unravel_key(("next", out_key)),
            )
        return tensordict

    def _forward_segments(self, tensordict: TensorDictBase) -> TensorDictBase:
        ndim = tensordict.batch_dims
        if ndim == 0:
            raise ValueError(
                f"{type(self).__name__}: the segment layout needs a time batch dimension, "
                f"got a tensordict with batch_size {tuple(tensordict.batch_size)}. Set the "
                "tensordict's batch_size to [*B, T], or use time_dim=None for transitions."
            )
        assert self.time_dim is not None  # forward sends time_dim=None to _forward_transitions
        time_dim = self.time_dim if self.time_dim >= 0 else self.time_dim + ndim
        if not 0 <= time_dim < ndim:
            raise ValueError(
                f"time_dim={self.time_dim} is out of range for batch_size "
                f"{tuple(tensordict.batch_size)}."
            )
        starts = self._episode_starts(tensordict, time_dim)
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            frames = self._get_frames(tensordict, in_key, ndim)
            if frames is None:
                continue
            frames = frames.movedim(time_dim, ndim - 1)
            cur = frames.reshape(-1, *frames.shape[-3:])
            ref_idx = torch.arange(cur.shape[0], dtype=torch.int64) - 1
            ref_idx[starts.movedim(time_dim, ndim - 1).reshape(-1).cpu()] = -1
            out, mask = self._augment(in_key, cur, cur, ref_idx)
            batch = frames.shape[:ndim]
            out = out.view(*batch, *out.shape[1:]).movedim(ndim - 1, time_dim)
            if mask is not None:
                mask = mask.view(*batch, *mask.shape[1:]).movedim(ndim - 1, time_dim)
            self._write(tensordict, out_key, mask, out)
        return tensordict

    def _episode_starts(self, tensordict: TensorDictBase, time_dim: int) -> torch.Tensor:
        """Boolean ``batch_size`` tensor: True where a frame has no predecessor."""
        starts = torch.zeros(tensordict.batch_size, dtype=torch.bool, device=tensordict.device)
        if tensordict.batch_size[time_dim] == 0:  # segments of no step: nothing to mark
            return starts
        starts.narrow(time_dim, 0, 1).fill_(True)  # a segment's first frame
        init = self._get_flag(tensordict, self.init_key)
        if init is not None:
            starts = starts | init
        done = self._get_flag(tensordict, self.done_key)
        if done is not None:
            after_done = torch.zeros_like(starts)
            steps = tensordict.batch_size[time_dim]
            after_done.narrow(time_dim, 1, steps - 1).copy_(done.narrow(time_dim, 0, steps - 1))
            starts = starts | after_done
        return starts

    def _get_flag(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor | None:
        flag = tensordict.get(key, None)
        if flag is None:
            return None
        batch = tensordict.batch_size
        if flag.shape[: len(batch)] != batch or flag[(0,) * len(batch)].numel() != 1:
            raise ValueError(
                f"'{key}' must have shape {tuple(batch)} or {(*batch, 1)} to mark episode "
                f"boundaries, got {tuple(flag.shape)}."
            )
        return flag.reshape(batch).to(torch.bool)

    def _get_frames(
        self, tensordict: TensorDictBase, key: NestedKey, batch_dims: int
    ) -> torch.Tensor | None:
        frames = tensordict.get(key, None)
        if frames is None:
            if self.missing_tolerance:
                return None
            raise KeyError(f"{type(self).__name__}: '{key}' not found in {tensordict}.")
        if not isinstance(frames, torch.Tensor):
            raise TypeError(f"'{key}' must be a tensor, got {type(frames).__name__}.")
        if frames.dtype != torch.uint8 and not frames.is_floating_point():
            raise TypeError(
                f"'{key}' must hold images as uint8 or floating point, got dtype {frames.dtype}."
            )
        if frames.requires_grad:
            raise ValueError(
                f"'{key}' requires grad, but the augmentation passes no gradient to its input "
                "(the mask is a step function): augment frames.detach(), or raw frames."
            )
        if frames.ndim != batch_dims + 3:
            raise ValueError(
                f"'{key}' must have shape [*batch, C, H, W] with batch "
                f"{tuple(tensordict.batch_size)}, got {tuple(frames.shape)} "
                f"({frames.ndim} dims, expected {batch_dims + 3})."
            )
        channels, _, width = frames.shape[-3:]
        if width in (1, 3, 4) and channels not in (1, 3, 4) and channels > width:
            raise ValueError(
                f"'{key}' of shape {tuple(frames.shape)} looks channels-last [..., H, W, C]; "
                "the transform reads [..., C, H, W] (e.g. PermuteTransform((-1, -3, -2)) first)."
            )
        if frames.is_floating_point() and not torch.isfinite(frames).all():
            raise ValueError(f"'{key}' holds non-finite values (NaN or inf): a mask needs numbers.")
        return frames

    # ---------------------------------------------------------------- specs
    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for in_key, out_key in zip(self.in_keys, self.out_keys, strict=True):
            if in_key not in observation_spec.keys(True, True):
                if self.missing_tolerance:
                    continue
                raise KeyError(f"{type(self).__name__}: '{in_key}' not in {observation_spec}.")
            spec = observation_spec[in_key]
            if len(spec.shape) < 3:
                raise ValueError(
                    f"'{in_key}' spec must have shape [*batch, C, H, W], got {tuple(spec.shape)}."
                )
            observation_spec[out_key] = self._augmented_spec(spec)
            if self.mask_key is not None:
                shape = (*spec.shape[:-3], 1, *spec.shape[-2:])
                observation_spec[self.mask_key] = Binary(
                    n=shape[-1], shape=shape, device=spec.device, dtype=torch.bool
                )
        return observation_spec

    def _augmented_spec(self, spec: TensorSpec) -> TensorSpec:
        shape = (*spec.shape[:-3], self.num_copies, *spec.shape[-3:])
        return spec.unsqueeze(-4).expand(shape).clone()

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(sigmas={self.sigmas}, kernel_sizes={self.kernel_sizes}, "
            f"perturbations=({describe(self.perturbations)}), threshold={self.threshold}, "
            f"first_frame={self.first_frame!r}, in_keys={self.in_keys}, "
            f"out_keys={self.out_keys}, mask_key={self.mask_key}, time_dim={self.time_dim})"
        )


def _as_list(keys) -> list:
    if isinstance(keys, (str, tuple)):
        return [keys]
    return list(keys)


def _suffixed(key: NestedKey, suffix: str) -> NestedKey:
    if isinstance(key, tuple):
        # only called on unravelled keys, whose parts are all str
        return (*key[:-1], cast(str, key[-1]) + suffix)
    return key + suffix


def _check_sigmas(sigmas: Sequence[float]) -> tuple[float, ...]:
    if isinstance(sigmas, (str, bytes)):
        raise TypeError(f"sigmas must be numbers, e.g. (1.0, 2.0), got the string {sigmas!r}.")
    if isinstance(sigmas, (int, float)):
        sigmas = (sigmas,)
    if any(isinstance(s, (str, bytes, bool)) for s in sigmas):
        raise TypeError(f"every sigma must be a number, got sigmas={tuple(sigmas)!r}.")
    sigmas = tuple(float(s) for s in sigmas)
    if not sigmas:
        raise ValueError("sigmas must hold at least one blur standard deviation.")
    bad = [s for s in sigmas if not (math.isfinite(s) and s > 0)]
    if bad:
        raise ValueError(f"every sigma must be a finite number > 0, got sigmas={sigmas}.")
    return sigmas


def _check_kernel_sizes(
    kernel_size: int | Sequence[int] | None, sigmas: tuple[float, ...]
) -> tuple[int, ...]:
    if kernel_size is None:
        return tuple(default_kernel_size(s) for s in sigmas)
    sizes = (kernel_size,) * len(sigmas) if isinstance(kernel_size, int) else tuple(kernel_size)
    if len(sizes) != len(sigmas):
        raise ValueError(
            f"kernel_size needs one value per sigma: got {len(sizes)} for sigmas={sigmas}."
        )
    if any(not isinstance(k, int) or k < 1 or k % 2 == 0 for k in sizes):
        raise ValueError(f"kernel_size must be odd positive integers, got {sizes}.")
    return sizes
