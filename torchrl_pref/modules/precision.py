"""Which precision a reward net's convolutions run in: the one the hardware runs fastest.

bfloat16 autocast pays only where the device computes it natively: CUDA GPUs of
compute capability 8.0 and above, CPUs with AMX or AVX-512 bf16. Elsewhere (AVX2-only
CPUs: most laptops and many cloud VMs) oneDNN emulates it, and the Nature CNN trained
5-20x slower than in float32 (docs/reward_learning.md has the figures per CPU kind).
``"auto"`` therefore decides in two steps:

1. where the device reports no native bf16, float32, at no cost;
2. otherwise a measurement of both precisions, bf16 only when it is clearly faster
   (``BF16_MARGIN``). :class:`~torchrl_pref.RewardTrainer` measures its own training
   step on the run's pairs (what a run pays for); a net used before any training
   measures its forward + backward on a small batch. Each choice is kept per process
   and in a per-machine cache file (:func:`cache_path`), so the processes of one
   machine agree, and an ensemble keeps the precision it resolved for the rest of its
   life (and in its checkpoints and saved files).

The measurement runs under ``torch.enable_grad()`` whatever the caller's autograd mode
(``no_grad``, ``inference_mode``), and leaves the caller's random streams and threads
as they were. Whatever runs the convolutions, rewards and losses are computed in float32
(:class:`~torchrl_pref.RewardEnsemble` runs its head outside autocast).
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import os
import statistics
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Literal

import torch
from torch import nn

Precision = Literal["auto", "float32", "bfloat16"]
PRECISIONS = ("auto", "float32", "bfloat16")
RESOLVED = ("float32", "bfloat16")
# bf16 must be at least this much faster than float32 to be chosen: float32 is exact
# where bf16 rounds, so a tie goes to float32.
BF16_MARGIN = 0.85
CACHE_ENV = "TORCHRL_PREF_CACHE_DIR"
NATIVE_BF16_ENV = "TORCHRL_PREF_NATIVE_BF16"

log = logging.getLogger(__name__)
_CHOICES: dict[tuple, str] = {}


def native_bf16(device: str | torch.device) -> bool:
    """Whether ``device`` reports native bfloat16 kernels (not that they are faster).

    ``TORCHRL_PREF_NATIVE_BF16=1`` (or ``0``) overrides what the hardware reports: the
    test suite runs the branch the machine does not take by itself (on a CPU without
    native bf16 the bf16 kernels are emulated there: slow, but correct).

    Examples:
        >>> native_bf16("cpu") in (True, False)
        True
    """
    forced = os.environ.get(NATIVE_BF16_ENV, "")
    if forced:
        if forced not in ("0", "1"):
            raise ValueError(f"{NATIVE_BF16_ENV} must be 0 or 1, got {forced!r}.")
        return forced == "1"
    return hardware_bf16(device)


def hardware_bf16(device: str | torch.device) -> bool:
    """What ``device`` itself reports (:func:`native_bf16` without the override)."""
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


@contextlib.contextmanager
def measuring(device: str | torch.device) -> Iterator[None]:
    """Autograd on (whatever the caller's mode), the caller's random streams restored.

    Examples:
        >>> with torch.no_grad(), measuring("cpu"):
        ...     torch.is_grad_enabled()
        True
        >>> torch.is_grad_enabled()
        True
    """
    device = torch.device(device)
    devices = [device] if device.type == "cuda" else []
    threads = torch.get_num_threads()
    try:
        with (
            torch.random.fork_rng(devices=devices),
            torch.inference_mode(False),
            torch.enable_grad(),
        ):
            yield
    finally:
        torch.set_num_threads(threads)


def time_precisions(
    step: Callable[[str], None], device: str | torch.device = "cpu", repeats: int = 3
) -> dict[str, float]:
    """Median seconds of ``step(precision)`` for float32 and bfloat16, measured interleaved.

    Each precision runs once untimed (kernel choice, allocation), then ``repeats``
    timed rounds alternate the two (each going first in turn), so a drift of the
    machine's speed (another job, a frequency change) falls on both. Runs under :func:`measuring`.

    Examples:
        >>> seconds = time_precisions(lambda precision: None, repeats=1)
        >>> sorted(seconds)
        ['bfloat16', 'float32']
    """
    device = torch.device(device)

    def timed(precision: str) -> float:
        start = time.perf_counter()
        step(precision)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        return time.perf_counter() - start

    times: dict[str, list[float]] = {p: [] for p in RESOLVED}
    with measuring(device):
        for precision in RESOLVED:
            timed(precision)
        for r in range(repeats):  # each precision goes first in turn
            for precision in RESOLVED if r % 2 == 0 else RESOLVED[::-1]:
                times[precision].append(timed(precision))
    return {p: statistics.median(t) for p, t in times.items()}


def measure_precisions(
    net: nn.Module,
    frame_shape: tuple[int, ...],
    extra_inputs: tuple[torch.Tensor, ...] = (),
    device: str | torch.device = "cpu",
    batch: int = 64,
    repeats: int = 3,
    channels_last: bool = True,
) -> dict[str, float]:
    """Seconds of one forward + backward of a copy of ``net`` in each precision.

    The copy leaves ``net`` and every random stream untouched (the frames are zeros);
    it runs with autograd on even inside ``torch.no_grad()``.

    Args:
        net: maps ``[N, C, H, W]`` float frames (and ``extra_inputs``) to ``[N]``.
        frame_shape: ``(C, H, W)``.
        extra_inputs: further inputs of batch ``batch`` (e.g. an action).
        device: where to measure.
        batch: frames per step.
        repeats: timed steps per precision (the median is kept).
        channels_last: lay the frames out as the ensemble does.

    Examples:
        >>> from torchrl_pref.modules.reward import PixelRewardNet
        >>> net = PixelRewardNet((1, 36, 36))
        >>> with torch.no_grad():
        ...     times = measure_precisions(net, (1, 36, 36), batch=4, repeats=1)
        >>> sorted(times)
        ['bfloat16', 'float32']
    """
    device = torch.device(device)
    with measuring(device):
        # a frozen net (requires_grad=False: a shipped reward) is timed as it trains
        probe = copy.deepcopy(net).to(device).requires_grad_(True)
        frames = torch.zeros(batch, *frame_shape, device=device)
        if channels_last:
            frames = frames.contiguous(memory_format=torch.channels_last)
        extra = tuple(x.to(device) for x in extra_inputs)

    def step(precision: str) -> None:
        probe.zero_grad(set_to_none=True)
        with torch.autocast(device.type, torch.bfloat16, enabled=precision == "bfloat16"):
            out = probe(frames, *extra)
        out.float().sum().backward()

    return time_precisions(step, device, repeats)


def cache_path() -> Path:
    """The per-machine file of ``auto``'s choices: ``$TORCHRL_PREF_CACHE_DIR/precision.json``
    (default ``$XDG_CACHE_HOME/torchrl_pref``, else ``~/.cache/torchrl_pref``).

    Examples:
        >>> cache_path().name
        'precision.json'
    """
    root: str | Path | None = os.environ.get(CACHE_ENV)
    if not root:
        base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
        root = Path(base) / "torchrl_pref"
    return Path(root) / "precision.json"


def _machine_key(device: torch.device, key: tuple) -> str:
    """What a measurement depends on: the hardware, the kernels torch may use, the net."""
    if device.type == "cpu":
        hardware = [cpu_model(), cpu_capability(), os.environ.get("ONEDNN_MAX_CPU_ISA", "")]
    else:
        hardware = [torch.cuda.get_device_name(device)] if device.type == "cuda" else []
    forced = os.environ.get(NATIVE_BF16_ENV, "")
    parts = [device.type, *hardware, forced, torch.__version__, torch.get_num_threads(), *key]
    return json.dumps([str(p) for p in parts])


def _read_cache(path: Path) -> dict[str, str]:
    if path.is_symlink():  # planted: neither read nor written through (replaced below)
        return {}
    try:
        cache = json.loads(path.read_text())
    except (OSError, ValueError):  # absent or damaged: measure again and rewrite it
        return {}
    if not isinstance(cache, dict):
        return {}
    return {k: v for k, v in cache.items() if isinstance(k, str) and v in RESOLVED}


def _write_cache(path: Path, cache: dict[str, str]) -> None:
    """``cache`` into ``path`` atomically, through a fresh temporary file (never a link)."""
    fd, temporary = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as file:
            file.write(json.dumps(cache, indent=1, sort_keys=True))
        os.replace(temporary, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(temporary)
        raise


def _cached_choice(machine_key: str, decide: Callable[[], str]) -> str:
    """``decide()`` once per machine and key: the cache file, read and written under a lock.

    A cache that cannot be locked, read or written (a read-only home, a full disk, a
    directory in its place) costs a measurement in this process, never the run.
    """
    from filelock import FileLock, Timeout

    path = cache_path()
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(path) + ".lock", timeout=600)
        lock.acquire()
    except (OSError, Timeout) as err:
        log.warning("precision cache %s unavailable (%s): measuring in this process", path, err)
        return decide()
    try:
        cache = _read_cache(path)
        if machine_key in cache:
            log.info(
                "precision='auto' chose %s (this machine's measurement, %s)",
                cache[machine_key],
                path,
            )
            return cache[machine_key]
        choice = cache[machine_key] = decide()
        try:
            _write_cache(path, cache)
        except OSError as err:
            log.warning("precision cache %s not written (%s): the choice holds here", path, err)
        return choice
    finally:
        lock.release()


def resolve_precision(
    precision: Precision,
    device: str | torch.device,
    measure: Callable[[], dict[str, float]] | None = None,
    key: tuple | Callable[[], tuple] = (),
) -> str:
    """``"float32"`` or ``"bfloat16"`` for ``precision`` on ``device``.

    ``"auto"`` is float32 where the device has no native bf16; otherwise ``measure()``
    (seconds per precision, called with autograd on) decides, once per machine and
    ``key`` (:func:`cache_path`). Each choice is logged.

    Args:
        precision: ``"auto"``, ``"float32"`` or ``"bfloat16"``.
        device: where the net runs.
        measure: returns ``{"float32": s, "bfloat16": s}``; without it, native bf16
            alone decides.
        key: what the measurement depends on besides the device (net shape, batch, ...),
            or a function giving it (called only where a measurement may be needed).

    Examples:
        >>> resolve_precision("float32", "cpu")
        'float32'
    """
    if precision not in PRECISIONS:
        raise ValueError(f"Unknown precision={precision!r}; expected one of {PRECISIONS}.")
    if precision != "auto":
        return precision
    device = torch.device(device)
    where = f"CPU capability {cpu_capability()}" if device.type == "cpu" else str(device)
    if not native_bf16(device):
        log.info("precision='auto' chose float32 on %s (no native bfloat16)", where)
        return "float32"
    if measure is None:
        log.info("precision='auto' chose bfloat16 on %s (native bfloat16)", where)
        return "bfloat16"
    key = key() if callable(key) else key
    cache_key = (str(device), torch.get_num_threads(), *key)
    if cache_key in _CHOICES:
        return _CHOICES[cache_key]

    def decide() -> str:
        with measuring(device):
            seconds = measure()
        ratio = seconds["bfloat16"] / max(seconds["float32"], 1e-12)
        chosen = "bfloat16" if ratio < BF16_MARGIN else "float32"
        log.info(
            "precision='auto' chose %s on %s (measured bf16/fp32 time %.2f)", chosen, where, ratio
        )
        return chosen

    choice = _CHOICES[cache_key] = _cached_choice(_machine_key(device, key), decide)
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
