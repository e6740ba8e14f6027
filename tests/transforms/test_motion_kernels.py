"""Tests of torchrl_pref.transforms._motion_kernels: the branches the machine picks, forced.

Each test makes the code read what another machine would give it (Numba missing, a
device that is not the CPU, an OS without transparent huge pages, other thread counts)
and checks what that branch does, so a CPU that never takes a branch still tests it
(docs/hardware_branches.md lists every such place).
"""

from __future__ import annotations

import mmap
import sys

import numba
import pytest
import torch
from tensordict import TensorDict

from tests._envs import textured_background
from torchrl_pref import MotionMaskAugment
from torchrl_pref.transforms import _motion_kernels as kernels
from torchrl_pref.transforms._motion_kernels import Plan, augment_frames, empty_cpu
from torchrl_pref.transforms.perturbations import (
    ColourJitter,
    GaussianBlur,
    RandomOverlay,
    draw_parameters,
)

SIGMAS = (1.0, 2.0)
CHAINS = {
    "moving blur (the paper)": None,
    "static blur + jitter + overlay": {
        "static": [GaussianBlur(), ColourJitter(), RandomOverlay(alpha=0.5)]
    },
}


def segments(dtype=torch.uint8, batch=2, steps=6, size=24) -> TensorDict:
    """Squares moving one pixel per step over a texture: ``[batch, steps]`` segments."""
    frames = []
    for b in range(batch):
        background = textured_background(size, size, 3, seed=b)
        clip = background.expand(steps, 3, size, size).clone()
        for t in range(steps):
            clip[t, :, 6:12, 3 + t : 9 + t] = 255
        frames.append(clip)
    return TensorDict(pixels=torch.stack(frames).to(dtype), batch_size=[batch, steps])


def augment(td: TensorDict, chain, backend: str = "auto") -> TensorDict:
    torch.manual_seed(0)  # the jitter and the overlay draw from the global RNG
    kwargs = {} if chain is None else {"perturbations": chain}
    return MotionMaskAugment(sigmas=SIGMAS, mask_key="m", backend=backend, **kwargs)(td.clone())


def assert_same_augmentation(a: TensorDict, b: TensorDict, dtype) -> None:
    assert a["pixels_aug"].dtype == b["pixels_aug"].dtype == dtype
    assert torch.equal(a["m"], b["m"])
    tolerance = 1 if dtype == torch.uint8 else 1e-4  # rounding of a float32 sum
    assert (a["pixels_aug"].double() - b["pixels_aug"].double()).abs().max() <= tolerance


def spy(monkeypatch, name: str) -> list:
    """Record the calls of ``_motion_kernels.<name>`` (still calling it)."""
    calls, real = [], getattr(kernels, name)

    def recorded(*args, **kwargs):
        calls.append(args[0].device)
        return real(*args, **kwargs)

    monkeypatch.setattr(kernels, name, recorded)
    return calls


# ------------------------------------------------------------------ the backend
def test_auto_takes_numba_on_cpu_when_it_is_installed(monkeypatch):
    numba_calls, torch_calls = (
        spy(monkeypatch, "_augment_numba"),
        spy(monkeypatch, "_augment_torch"),
    )
    augment(segments(), None)
    assert len(numba_calls) == 1 and torch_calls == []


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
@pytest.mark.parametrize("chain", CHAINS.values(), ids=CHAINS.keys())
def test_without_numba_auto_falls_back_to_torch_with_numba_s_result(monkeypatch, chain, dtype):
    """A machine without Numba: ``auto`` runs the PyTorch kernel, which gives the fused
    kernel's frames and mask (within a rounding) on the same input and random draws."""
    td = segments(dtype)
    fused = augment(td, chain, backend="numba")
    monkeypatch.setitem(sys.modules, "numba", None)  # `import numba` raises ImportError
    assert not kernels.numba_available()

    def no_numba(*args, **kwargs):
        raise AssertionError("auto ran the Numba kernel although Numba is missing")

    monkeypatch.setattr(kernels, "_augment_numba", no_numba)
    fallback = augment(td, chain)
    assert_same_augmentation(fallback, fused, dtype)
    assert fallback["m"][:, 1:].any() and not fallback["m"][:, 0].any()


@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
@pytest.mark.parametrize("perturb_first", [False, True])
@pytest.mark.parametrize("blur", [(True, False), (False, True), (True, True)])
def test_off_the_cpu_auto_takes_torch_and_keeps_every_tensor_on_the_frames_device(
    monkeypatch, dtype, perturb_first, blur
):
    """What a CUDA tensor meets, without a GPU: on the ``meta`` device (not the CPU)
    ``auto`` must pick the PyTorch kernel, and that kernel must create nothing on the
    CPU that meets the frames (a meta tensor refuses a CPU operand, as CUDA does)."""
    numba_calls, torch_calls = (
        spy(monkeypatch, "_augment_numba"),
        spy(monkeypatch, "_augment_torch"),
    )
    cur = torch.zeros(6, 3, 16, 16, dtype=dtype, device="meta")
    ref_idx = torch.tensor([-1, 0, 1, -1, 3, 4])  # on the CPU, as the transform builds it
    chains = {r: [GaussianBlur()] for r, on in zip(("moving", "static"), blur, strict=True) if on}
    plan = Plan(blur, (False, False), draw_parameters(chains, cur, 2), perturb_first)
    out, mask = augment_frames(cur, cur, ref_idx, SIGMAS, (7, 13), 0.0, plan, want_mask=True)
    assert numba_calls == [] and torch_calls == [torch.device("meta")]
    assert out.device.type == mask.device.type == "meta"
    assert out.shape == (6, 2, 3, 16, 16) and out.dtype == dtype
    assert mask.shape == (6, 1, 16, 16) and mask.dtype == torch.bool


def test_numba_refuses_a_tensor_off_the_cpu():
    cur = torch.zeros(2, 3, 16, 16, device="meta")
    plan = Plan((True, False), (False, False), draw_parameters({}, cur, 1))
    with pytest.raises(ValueError, match="CPU tensors only"):
        augment_frames(cur, cur, torch.tensor([-1, 0]), (1.0,), (7,), 0.0, plan, False, "numba")


# ------------------------------------------------------------------ threads
@pytest.mark.parametrize("torch_threads", [1, 10_000])
def test_numba_runs_on_torch_s_threads_capped_by_numba_s_pool(monkeypatch, torch_threads):
    """The kernel takes torch's intra-op thread count (what a run set for its phase),
    but never more than Numba's pool (``NUMBA_NUM_THREADS``, the machine's cores)."""
    reference = augment(segments(), None, backend="torch")
    requested, real = [], numba.set_num_threads

    def recorded(n):
        requested.append(n)
        real(n)

    monkeypatch.setattr(numba, "set_num_threads", recorded)
    monkeypatch.setattr(torch, "get_num_threads", lambda: torch_threads)
    out = augment(segments(), None, backend="numba")
    assert requested == [min(torch_threads, numba.config.NUMBA_NUM_THREADS)]
    assert_same_augmentation(out, reference, torch.uint8)


@pytest.mark.parametrize("preset", [None, "workqueue"])
def test_numba_s_threading_layer_is_forksafe_unless_the_environment_names_one(monkeypatch, preset):
    if preset is None:
        monkeypatch.delenv("NUMBA_THREADING_LAYER", raising=False)
    else:
        monkeypatch.setenv("NUMBA_THREADING_LAYER", preset)
    monkeypatch.setattr(numba.config, "THREADING_LAYER", "default")
    kernels._numba_kernel.__wrapped__()  # the uncached builder: decorating compiles nothing
    layer = numba.config.THREADING_LAYER
    assert layer == ("forksafe" if preset is None else "default")


# ------------------------------------------------------------------ huge pages
BIG = kernels._HUGE_PAGE_MIN_BYTES + 1  # bytes: just over the threshold


def big_shape(dtype: torch.dtype) -> tuple[int]:
    return (BIG // torch.empty((), dtype=dtype).element_size() + 1,)


@pytest.fixture
def maps(monkeypatch):
    """The ``mmap.mmap`` buffers made (with the advice each got); the OS offers huge pages."""
    made = []

    class Recording(mmap.mmap):
        refuse = False  # a kernel with transparent huge pages disabled: EINVAL

        def __init__(self, *args, **kwargs):
            self.advice = []
            made.append(self)

        def madvise(self, option, *args):
            self.advice.append(option)
            if self.refuse:
                raise OSError(22, "Invalid argument")
            return super().madvise(option, *args)

    monkeypatch.setattr(mmap, "MADV_HUGEPAGE", getattr(mmap, "MADV_HUGEPAGE", 14), raising=False)
    monkeypatch.setattr(mmap, "mmap", Recording)
    return made


def plain(tensor: torch.Tensor) -> bool:
    """A ``torch.empty`` tensor (one over an mmap buffer cannot resize its storage)."""
    return tensor.untyped_storage().resizable()


@pytest.mark.parametrize("dtype", [torch.float32, torch.uint8])
def test_a_large_output_is_backed_by_huge_pages_where_the_os_has_them(maps, dtype):
    shape = big_shape(dtype)
    out = empty_cpu(shape, dtype)
    assert len(maps) == 1 and maps[0].advice == [mmap.MADV_HUGEPAGE] and not plain(out)
    assert out.shape == shape and out.dtype == dtype
    out.fill_(3)  # writable: the kernels write their output into it
    assert out.double().sum().item() == 3.0 * shape[0]


def test_without_madv_hugepage_a_large_output_is_a_plain_tensor(maps, monkeypatch):
    monkeypatch.delattr(mmap, "MADV_HUGEPAGE")  # macOS, old kernels
    out = empty_cpu(big_shape(torch.float32), torch.float32)
    assert maps == [] and plain(out) and out.shape == big_shape(torch.float32)


def test_a_kernel_that_refuses_the_advice_still_gives_a_buffer(maps, monkeypatch):
    monkeypatch.setattr(mmap.mmap, "refuse", True)
    out = empty_cpu(big_shape(torch.uint8), torch.uint8)
    assert len(maps) == 1 and maps[0].advice == [mmap.MADV_HUGEPAGE] and not plain(out)
    out[-1] = 7
    assert out[-1].item() == 7


def test_a_small_output_never_maps_pages(maps):
    assert plain(empty_cpu((4, 3, 8, 8), torch.float32)) and maps == []


def test_the_numba_kernel_writes_the_same_frames_with_and_without_huge_pages(maps, monkeypatch):
    td = segments(size=84, batch=3, steps=10)  # [30, 2, 3, 84, 84] float32: over 4 MiB
    td = TensorDict(pixels=td["pixels"].float(), batch_size=td.batch_size)
    mapped = augment(td, None, backend="numba")
    assert len(maps) == 1
    monkeypatch.delattr(mmap, "MADV_HUGEPAGE")
    unmapped = augment(td, None, backend="numba")
    assert len(maps) == 1  # no new buffer: a plain tensor
    assert torch.equal(mapped["pixels_aug"], unmapped["pixels_aug"])


# ------------------------------------------------------------------ TF32 on CUDA
def cudnn_precisions() -> tuple[str, str]:
    return torch.backends.cudnn.conv.fp32_precision, torch.backends.cudnn.rnn.fp32_precision


def set_cudnn_precisions(conv: str, rnn: str) -> None:
    torch.backends.cudnn.conv.fp32_precision = conv
    torch.backends.cudnn.rnn.fp32_precision = rnn


@pytest.fixture
def cudnn_settings():
    """cuDNN's float32 settings as they were before the test (torch's default), after it."""
    before = cudnn_precisions()
    yield
    if before == ("tf32", "tf32"):
        torch.backends.cudnn.allow_tf32 = True
    else:
        set_cudnn_precisions(*before)


@pytest.mark.usefixtures("cudnn_settings")
@pytest.mark.parametrize("user", [None, False, ("ieee", "ieee"), ("tf32", "ieee")])
def test_on_cuda_the_blur_convolutions_run_in_ieee_float32_and_the_settings_come_back(user):
    """Ampere and later GPUs run cuDNN's float32 convolutions in TF32 by default (0.12
    of a 0-255 float frame off the CPU kernels). For a CUDA device the blur switches
    cuDNN to IEEE float32 inside (the settings torch reads are plain flags, readable
    and settable without a GPU) and restores whatever was set, a user's own included."""
    from torchrl_pref.transforms._motion_kernels import ieee_float32_convolutions

    if user is False:
        torch.backends.cudnn.allow_tf32 = False  # the legacy switch
    elif user is not None:
        set_cudnn_precisions(*user)  # the per-op API
    before = cudnn_precisions()
    with ieee_float32_convolutions(torch.device("cuda")):
        assert cudnn_precisions() == ("none", "none")  # no TF32 for cuDNN at all
        assert torch.backends.cudnn.allow_tf32 is False  # and torch's legacy read works
    assert cudnn_precisions() == before
    if user in (None, False):  # a state of the legacy switch stays readable through it
        assert torch.backends.cudnn.allow_tf32 is (user is None)
    with pytest.raises(RuntimeError, match="boom"), ieee_float32_convolutions(torch.device("cuda")):
        raise RuntimeError("boom")
    assert cudnn_precisions() == before
    for device in ("cpu", "meta"):  # no cuDNN there: nothing is touched
        with ieee_float32_convolutions(torch.device(device)):
            assert cudnn_precisions() == before


def test_the_torch_blur_asks_for_ieee_float32_on_the_frames_device(monkeypatch):
    asked = []
    real = kernels.ieee_float32_convolutions

    def recorded(device):
        asked.append(device)
        return real(device)

    monkeypatch.setattr(kernels, "ieee_float32_convolutions", recorded)
    augment(segments(torch.float32), None, backend="torch")
    cur = torch.zeros(2, 3, 16, 16, device="meta")
    plan = Plan((True, False), (False, False), draw_parameters({}, cur, 1))
    augment_frames(cur, cur, torch.tensor([-1, 0]), (1.0,), (7,), 0.0, plan, False, "torch")
    assert asked == [torch.device("cpu"), torch.device("meta")]


def test_a_second_process_reads_numba_s_compiled_kernel_from_its_disk_cache():
    """The kernel was compiled in every process (14 s) while its cache file was written and
    never read (a kernel made by calling a function); now the second process loads it."""
    import subprocess
    import sys

    script = (
        "import torch; from tensordict import TensorDict\n"
        "from torchrl_pref import MotionMaskAugment\n"
        "from torchrl_pref.transforms import _motion_kernels as k\n"
        "f = torch.randint(0, 256, (1, 4, 1, 36, 36), dtype=torch.uint8)\n"
        "MotionMaskAugment(sigmas=(1.0,))(TensorDict(pixels=f, batch_size=[1, 4]))\n"
        "s = k._numba_kernel().stats; print(len(s.cache_hits), len(s.cache_misses))\n"
    )
    runs = [
        subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True)
        for _ in range(2)
    ]
    hits, misses = map(int, runs[1].stdout.split())
    assert hits >= 1 and misses == 0, [r.stdout for r in runs]
