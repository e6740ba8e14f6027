"""Which precision a reward net's convolutions run in: the one the hardware runs fastest.

bfloat16 autocast pays only where the device computes it natively: CUDA GPUs of
compute capability 8.0 and above, CPUs with AMX or AVX-512 bf16. Elsewhere (AVX2-only
CPUs: most laptops and many cloud VMs) oneDNN emulates it, and the Nature CNN trained
5-20x slower than in float32 (docs/reward_learning.md has the figures per CPU kind).
``"auto"`` therefore decides in two steps:

1. where the device reports no native bf16, float32, at no cost;
2. otherwise a micro-measurement: forward + backward of the actual net on a small
   batch, in both precisions, once per process for each (device, net shape, threads);
   bf16 only when it is clearly faster (``BF16_MARGIN``).

Whatever runs the convolutions, rewards and losses are computed in float32
(:class:`~torchrl_pref.RewardEnsemble` runs its head outside autocast).
"""

from __future__ import annotations

import contextlib
import copy
import logging
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

import torch
from torch import nn

Precision = Literal["auto", "float32", "bfloat16"]
PRECISIONS = ("auto", "float32", "bfloat16")
# bf16 must be at least this much faster than float32 to be chosen: float32 is exact
# where bf16 rounds, so a tie goes to float32.
BF16_MARGIN = 0.85

log = logging.getLogger(__name__)
_CHOICES: dict[tuple, str] = {}


def native_bf16(device: str | torch.device) -> bool:
    """Whether ``device`` reports native bfloat16 kernels (not that they are faster).

    Examples:
        >>> native_bf16("cpu") in (True, False)
        True
    """
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported(including_emulation=False)
    if device.type == "cpu":
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    return False


def cpu_capability() -> str:
    """ATen's CPU kernel level (``"AVX2"``, ``"AVX512"``, ...), written beside timings."""
    return torch.backends.cpu.get_cpu_capability()


def cpu_kind() -> dict[str, str]:
    """The CPU model and ATen's kernel level, written beside every timing and result.

    Examples:
        >>> sorted(cpu_kind())
        ['cpu', 'cpu_capability']
    """
    return {"cpu": cpu_model(), "cpu_capability": cpu_capability()}


def cpu_model() -> str:
    """``lscpu``'s model name, written beside every timing and result."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    import platform

    return platform.processor() or platform.machine()


def _seconds(step: Callable[[], None], device: torch.device, repeats: int) -> float:
    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    step()  # the first call picks kernels and allocates
    sync()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        step()
        sync()
        best = min(best, time.perf_counter() - start)
    return best


def measure_precisions(
    net: nn.Module,
    frame_shape: tuple[int, ...],
    extra_inputs: tuple[torch.Tensor, ...] = (),
    device: str | torch.device = "cpu",
    batch: int = 64,
    repeats: int = 2,
    channels_last: bool = True,
) -> dict[str, float]:
    """Seconds of one forward + backward of a copy of ``net`` in each precision.

    The copy leaves ``net`` and every random stream untouched (the frames are zeros).

    Args:
        net: maps ``[N, C, H, W]`` float frames (and ``extra_inputs``) to ``[N]``.
        frame_shape: ``(C, H, W)``.
        extra_inputs: further inputs of batch ``batch`` (e.g. an action).
        device: where to measure.
        batch: frames per step.
        repeats: timed steps per precision (the best is kept).
        channels_last: lay the frames out as the ensemble does.

    Examples:
        >>> from torchrl_pref.modules.reward import PixelRewardNet
        >>> times = measure_precisions(PixelRewardNet((1, 36, 36)), (1, 36, 36), batch=4)
        >>> sorted(times)
        ['bfloat16', 'float32']
    """
    device = torch.device(device)
    probe = copy.deepcopy(net).to(device)
    frames = torch.zeros(batch, *frame_shape, device=device)
    if channels_last:
        frames = frames.contiguous(memory_format=torch.channels_last)
    extra = tuple(x.to(device) for x in extra_inputs)

    def step(dtype: torch.dtype | None) -> Callable[[], None]:
        def run() -> None:
            probe.zero_grad(set_to_none=True)
            ctx = (
                torch.autocast(device_type=device.type, dtype=dtype)
                if dtype is not None
                else contextlib.nullcontext()
            )
            with ctx:
                out = probe(frames, *extra)
            out.float().sum().backward()

        return run

    return {
        "float32": _seconds(step(None), device, repeats),
        "bfloat16": _seconds(step(torch.bfloat16), device, repeats),
    }


def resolve_precision(
    precision: Precision,
    device: str | torch.device,
    measure: Callable[[], dict[str, float]] | None = None,
    key: tuple = (),
) -> str:
    """``"float32"`` or ``"bfloat16"`` for ``precision`` on ``device``.

    ``"auto"`` is float32 where the device has no native bf16; otherwise ``measure()``
    (seconds per precision) decides, once per process and ``key``. Each choice is logged.

    Args:
        precision: ``"auto"``, ``"float32"`` or ``"bfloat16"``.
        device: where the net runs.
        measure: returns ``{"float32": s, "bfloat16": s}``; without it, native bf16
            alone decides.
        key: what the measurement depends on besides the device (net shape, ...).

    Examples:
        >>> resolve_precision("float32", "cpu")
        'float32'
        >>> resolve_precision("auto", "cpu", measure=lambda: {"float32": 1.0, "bfloat16": 3.0})
        'float32'
    """
    if precision not in PRECISIONS:
        raise ValueError(f"Unknown precision={precision!r}; expected one of {PRECISIONS}.")
    if precision != "auto":
        return precision
    device = torch.device(device)
    cache_key = (str(device), torch.get_num_threads(), *key)
    if cache_key in _CHOICES:
        return _CHOICES[cache_key]
    if not native_bf16(device):
        choice, why = "float32", "no native bfloat16"
    elif measure is None:
        choice, why = "bfloat16", "native bfloat16"
    else:
        seconds = measure()
        ratio = seconds["bfloat16"] / seconds["float32"]
        choice = "bfloat16" if ratio < BF16_MARGIN else "float32"
        why = f"measured bf16/fp32 time {ratio:.2f}"
    where = f"CPU capability {cpu_capability()}" if device.type == "cpu" else str(device)
    log.info("precision='auto' chose %s on %s (%s)", choice, where, why)
    _CHOICES[cache_key] = choice
    return choice


@contextlib.contextmanager
def num_threads(threads: int | None) -> Iterator[None]:
    """Torch's intra-op threads set to ``threads`` inside the block (None: unchanged).

    Each phase of a run gets the threads that pay: on a 2-core AMD EPYC (AVX2) the
    reward nets' convolutions ran 1.65x faster on two threads than on one, while SAC's
    small MLPs and the collector ran slower on two.

    Examples:
        >>> before = torch.get_num_threads()
        >>> with num_threads(1):
        ...     torch.get_num_threads()
        1
        >>> torch.get_num_threads() == before
        True
    """
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)
