"""Fused motion-mask + Gaussian-blur kernels behind :class:`MotionMaskAugment`.

Two implementations compute the same thing on flattened frames ``[N, C, H, W]``:

* a Numba kernel for CPU tensors that reads each frame and its predecessor once,
  computes the mask once for all sigmas, blurs each plane with a separable
  reflect-101 Gaussian in a cache-resident buffer and writes the composed output
  directly (no intermediate full-size tensors, no dtype round trip for uint8);
* a PyTorch kernel (two 1-D convolutions, every sigma in one call) for CUDA and
  any device Numba cannot reach.

``benchmarks/augment.py`` measures both against a per-frame ``cv2.GaussianBlur``
loop; the CPU default is the one the numbers favour.
"""

from __future__ import annotations

import contextlib
import math
import mmap
import threading
from collections.abc import Iterator, Sequence
from functools import lru_cache
from typing import Any, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from torchrl_pref.transforms.perturbations import Parameters

BACKENDS = ("auto", "numba", "torch")

# Numba's default (workqueue) threading layer aborts on concurrent launches from
# two Python threads; serialising the calls is cheap next to the kernel itself.
_NUMBA_LOCK = threading.Lock()


def default_kernel_size(sigma: float) -> int:
    """Odd kernel size covering +-3 sigma: ``2 * ceil(3 * sigma) + 1``."""
    return 2 * math.ceil(3 * sigma) + 1


def gaussian_kernel_1d(sigma: float, size: int) -> torch.Tensor:
    """Normalised 1-D Gaussian taps (float64), as ``cv2.getGaussianKernel``."""
    radius = size // 2
    x = torch.arange(-radius, radius + 1, dtype=torch.float64)
    taps = torch.exp(-(x**2) / (2.0 * sigma**2))
    return taps / taps.sum()


@lru_cache(maxsize=64)
def _kernel_table(
    sigmas: tuple[float, ...], sizes: tuple[int, ...]
) -> tuple[np.ndarray, np.ndarray]:
    """Centred taps ``[K, 2 * rmax + 1]`` (float32, zero beyond each radius) and radii ``[K]``.

    One table serves both backends: the convolutions take it as it is, the Numba
    kernel reads kernel ``k``'s taps from column ``rmax - radii[k]`` on.
    """
    radii = np.array([s // 2 for s in sizes], dtype=np.int64)
    rmax = int(radii.max())
    weights = np.zeros((len(sigmas), 2 * rmax + 1), dtype=np.float32)
    for k, (sigma, size) in enumerate(zip(sigmas, sizes, strict=True)):
        weights[k, rmax - radii[k] : rmax + radii[k] + 1] = gaussian_kernel_1d(sigma, size).numpy()
    return weights, radii


@lru_cache(maxsize=1)
def _numba_kernel():
    import os

    import numba

    if "NUMBA_THREADING_LAYER" not in os.environ:
        # GNU OpenMP, Numba's usual pick, kills forked children (ParallelEnv, collectors).
        numba.config.THREADING_LAYER = "forksafe"
    from torchrl_pref.transforms._motion_numba import fused

    return fused


def numba_available() -> bool:
    """Whether the Numba CPU kernel can be used."""
    try:
        import numba  # noqa: F401
    except ImportError:
        return False
    return True


# Above this size the output is backed by transparent huge pages where the OS
# allows it: page faults on a fresh [32, 50, 3, 3, 84, 84] float32 output cost as
# much as the blur itself here (benchmarks/augment.py: 14.7k -> 24.4k frames/s).
_HUGE_PAGE_MIN_BYTES = 4 << 20


def empty_cpu(shape: tuple[int, ...], dtype: torch.dtype) -> torch.Tensor:
    """An uninitialised CPU tensor, on huge pages when it is large and the OS supports it."""
    nbytes = math.prod(shape) * torch.empty((), dtype=dtype).element_size()
    advice = getattr(mmap, "MADV_HUGEPAGE", None)
    if nbytes < _HUGE_PAGE_MIN_BYTES or advice is None:
        return torch.empty(shape, dtype=dtype)
    buffer = mmap.mmap(-1, nbytes, flags=mmap.MAP_PRIVATE | mmap.MAP_ANONYMOUS)
    with contextlib.suppress(OSError):  # without the advice it is a small-page buffer
        buffer.madvise(advice)
    return torch.frombuffer(buffer, dtype=dtype).view(shape)


def _augment_numba(cur, ref, ref_idx, sigmas, sizes, threshold, plan, want_mask):
    import numba

    n, c, h, w = cur.shape
    weights, radii = _kernel_table(tuple(sigmas), tuple(sizes))
    out = empty_cpu((n, len(sigmas), c, h, w), cur.dtype)
    mask = torch.empty((n, h, w) if want_mask else (0, 0, 0), dtype=torch.bool)
    params = plan.parameters
    kernel = _numba_kernel()
    with _NUMBA_LOCK:
        threads = max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS))
        numba.set_num_threads(threads)
        kernel(
            cur.numpy(),
            ref.numpy(),
            ref_idx.numpy(),
            weights,
            radii,
            np.float32(threshold),
            np.array(plan.blur, np.bool_),
            np.array(plan.pointwise, np.bool_),
            params.gain.numpy(),
            params.offset.numpy(),
            params.alpha.numpy(),
            params.source.numpy(),
            params.bank.numpy(),
            bool(plan.perturb_first),
            cur.dtype == torch.uint8,
            out.numpy(),
            mask.numpy(),
        )
    return out, (mask.unsqueeze(1) if want_mask else None)


# cuDNN's (conv, RNN) float32 settings that torch's legacy switch ``allow_tf32`` gives
_LEGACY_TF32 = {("tf32", "tf32"): True, ("none", "none"): False}


@contextlib.contextmanager
def ieee_float32_convolutions(device: torch.device) -> Iterator[None]:
    """cuDNN's float32 convolutions in IEEE float32 inside the block, where ``device`` is CUDA.

    On Ampere and later GPUs cuDNN runs float32 convolutions in TF32 by default (a
    10-bit mantissa): the blur of a 0-255 float frame then differs from the CPU
    kernels' by up to ~0.12, and 5e-4 on a [0, 1] frame. Switched with torch's
    ``cudnn.allow_tf32`` (a per-op setting of the newer API would make every read of
    ``allow_tf32`` raise meanwhile), then put back as it was. Elsewhere nothing changes.
    """
    if device.type != "cuda":
        yield
        return
    # torch swaps the module for a CudnnModule at import; its per-op ``conv``/``rnn``
    # precision properties are missing from the module's stubs.
    cudnn: Any = torch.backends.cudnn
    before = (cudnn.conv.fp32_precision, cudnn.rnn.fp32_precision)
    cudnn.allow_tf32 = False
    try:
        yield
    finally:
        if before in _LEGACY_TF32:
            cudnn.allow_tf32 = _LEGACY_TF32[before]
        else:  # set per op by the user: put each back
            cudnn.conv.fp32_precision, cudnn.rnn.fp32_precision = before


def _blur_torch(frames: torch.Tensor, sigmas, sizes) -> torch.Tensor:
    """Separable reflect-101 blur of float frames ``[N, C, H, W]`` -> ``[N, K, C, H, W]``."""
    n, c, h, w = frames.shape
    table, _ = _kernel_table(tuple(sigmas), tuple(sizes))
    taps = torch.from_numpy(table).to(frames.device, frames.dtype)
    k, size = taps.shape
    r = size // 2
    planes = frames.reshape(n * c, 1, h, w)
    with ieee_float32_convolutions(frames.device):  # the CPU kernels' float32, not TF32
        vertical = F.conv2d(F.pad(planes, (0, 0, r, r), mode="reflect"), taps.view(k, 1, size, 1))
        both = F.conv2d(
            F.pad(vertical, (r, r, 0, 0), mode="reflect"), taps.view(k, 1, 1, size), groups=k
        )
    return both.view(n, c, k, h, w).transpose(1, 2)


def _augment_torch(cur, ref, ref_idx, sigmas, sizes, threshold, plan, want_mask):
    has_ref = (ref_idx >= 0).to(cur.device).view(-1, 1, 1, 1)
    predecessor = ref.index_select(0, ref_idx.clamp(min=0).to(ref.device))
    if cur.dtype == torch.uint8:
        # max - min avoids the wrap-around of uint8 subtraction.
        diff = torch.maximum(cur, predecessor) - torch.minimum(cur, predecessor)
        moved = (diff > threshold).any(dim=1, keepdim=True)
    else:
        moved = ((cur - predecessor).abs() > threshold).any(dim=1, keepdim=True)
    moved &= has_ref
    work = cur if cur.dtype == torch.float64 else cur.float()
    plain = work.unsqueeze(1).expand(-1, len(sigmas), -1, -1, -1)
    blurred = _blur_torch(work, sigmas, sizes) if any(plan.blur) else None
    params = plan.parameters
    bank = params.bank.to(work.dtype)
    out = plain
    for r, inside in enumerate((moved, ~moved)):
        if not (plan.blur[r] or plan.pointwise[r]):
            continue
        value = blurred if plan.blur[r] else plain
        if plan.pointwise[r]:
            gain = params.gain[:, :, r].to(work).view(*value.shape[:3], 1, 1)
            offset = params.offset[:, :, r].to(work).view(*value.shape[:3], 1, 1)
            value = value * gain + offset
            alpha = params.alpha[:, :, r].to(work).view(*value.shape[:2], 1, 1, 1)
            if bool((alpha > 0).any()):
                images = bank[params.source.to(bank.device)] if bank.shape[0] else value
                value = (1 - alpha) * value + alpha * images
        # a first frame is copied whole, or (perturb_first) all static
        region = (inside & (has_ref | plan.perturb_first)).unsqueeze(1)
        out = torch.where(region, value, out)
    if cur.dtype == torch.uint8:
        out = torch.floor(out + 0.5).clamp_(0, 255).to(torch.uint8)
    else:
        out = out.to(cur.dtype)
    return out, (moved if want_mask else None)


class Plan(NamedTuple):
    """What each region gets: ``blur`` and ``pointwise`` (jitter or overlay) per region
    ``(moving, static)``, the call's random factors, and whether a frame without
    predecessor is perturbed as all static (``perturb_first``) or copied."""

    blur: tuple[bool, bool]
    pointwise: tuple[bool, bool]
    parameters: Parameters
    perturb_first: bool = False


def augment_frames(
    cur: torch.Tensor,
    ref: torch.Tensor,
    ref_idx: torch.Tensor,
    sigmas: Sequence[float],
    kernel_sizes: Sequence[int],
    threshold: float,
    plan: Plan,
    want_mask: bool,
    backend: str = "auto",
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Motion-masked perturbation of flattened frames.

    Args:
        cur: frames ``[N, C, H, W]`` (uint8 or floating point).
        ref: frames the predecessors are read from, same trailing shape as ``cur``.
        ref_idx: int64 ``[N]``; ``ref[ref_idx[n]]`` precedes ``cur[n]``, ``-1``
            marks a first frame (empty mask, copied unchanged for either region).
        sigmas: blur standard deviations, one output copy each.
        kernel_sizes: odd kernel size per sigma.
        threshold: a pixel moved where any channel differs by more than this.
        plan: what each region gets, with the random factors of
            :func:`~torchrl_pref.transforms.perturbations.draw_parameters`.
        want_mask: also return the boolean mask ``[N, 1, H, W]``.
        backend: ``"numba"``, ``"torch"`` or ``"auto"`` (Numba on CPU when installed).

    Returns:
        The augmented copies ``[N, K, C, H, W]`` in ``cur``'s dtype, and the mask or None.
    """
    if backend == "auto" and cur.dtype == torch.float64:
        backend = "torch"  # the fused kernel computes in float32
    if backend == "auto":
        backend = "numba" if cur.device.type == "cpu" and numba_available() else "torch"
    if backend == "numba":
        if cur.device.type != "cpu":
            raise ValueError(f"backend='numba' runs on CPU tensors only, got device {cur.device}.")
        native = cur.dtype in (torch.uint8, torch.float32)
        work_cur = cur if native else cur.float()
        work_ref = ref if native else ref.float()
        if not native:
            float_bank = plan.parameters._replace(bank=plan.parameters.bank.float())
            plan = plan._replace(parameters=float_bank)
        out, mask = _augment_numba(
            work_cur.contiguous(),
            work_ref.contiguous(),
            ref_idx.to(torch.int64).contiguous(),
            sigmas,
            kernel_sizes,
            threshold,
            plan,
            want_mask,
        )
        return (out if native else out.to(cur.dtype)), mask
    if backend == "torch":
        return _augment_torch(
            cur,
            ref,
            ref_idx.to(torch.int64),
            sigmas,
            kernel_sizes,
            threshold,
            plan,
            want_mask,
        )
    raise ValueError(f"Unknown backend {backend!r}; expected one of {BACKENDS}.")
