"""Property-based fuzz of the transform, the loss and the preference buffer (hypothesis).

The property, for random shapes, dtypes, values and call orders: either a clear
exception (``ValueError``, ``TypeError`` or ``KeyError`` with a message) or a
correct result; a refused call changes nothing (the input tensordict, the files
of the buffer).
"""

from __future__ import annotations

import hashlib
import shutil
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, precondition, rule
from tensordict import TensorDict

from torchrl_pref import MotionMaskAugment, PreferenceBuffer, PreferenceLoss, RewardEnsemble

CLEAR = (ValueError, TypeError, KeyError)
FUZZ = settings(
    max_examples=40,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)

DTYPES = [torch.uint8, torch.float32, torch.float64, torch.float16, torch.int64, torch.bool]


@st.composite
def frames(draw, min_steps=1):
    batch = draw(st.lists(st.integers(0, 2), max_size=2))
    steps = draw(st.integers(min_steps, 4))
    channels = draw(st.sampled_from([1, 3]))
    height, width = draw(st.integers(2, 12)), draw(st.integers(2, 12))
    dtype = draw(st.sampled_from([torch.uint8, torch.float32, *DTYPES]))
    shape = (*batch, steps, channels, height, width)
    seed = draw(st.integers(0, 2**31 - 1))
    gen = torch.Generator().manual_seed(seed)
    values = torch.randint(0, 4, shape, generator=gen)  # few levels: many unchanged pixels
    x = (values * 60).to(dtype) if dtype != torch.bool else values.bool()
    if dtype.is_floating_point and draw(st.booleans()):
        x = x / 255
        if x.numel() and draw(st.integers(0, 9)) == 0:
            x.view(-1)[draw(st.integers(0, x.numel() - 1))] = draw(
                st.sampled_from([float("nan"), float("inf")])
            )
    return x, batch


def assert_clear(err: Exception) -> None:
    event(f"refused: {type(err).__name__}: {str(err)[:60]}")
    assert isinstance(err, CLEAR), f"{type(err).__name__}: {err}"
    assert str(err).strip(), "an error without a message"


@FUZZ
@given(
    data=frames(),
    sigmas=st.lists(st.sampled_from([0.5, 0.8, 1.0, 2.5]), min_size=1, max_size=2),
    region=st.sampled_from(["moving", "static"]),
    backend=st.sampled_from(["auto", "torch"]),
)
def test_motion_mask_augment_gives_a_clear_error_or_the_paper_s_frames(
    data, sigmas, region, backend
):
    x, batch = data
    td = TensorDict(pixels=x.clone(), batch_size=[*batch, x.shape[len(batch)]])
    try:
        out = MotionMaskAugment(sigmas=sigmas, region=region, backend=backend)(td)
    except Exception as err:
        assert_clear(err)
        # nothing written into the input
        torch.testing.assert_close(td["pixels"], x, rtol=0, atol=0, equal_nan=True)
        return
    event("accepted")
    assert x.dtype == torch.uint8 or (x.is_floating_point() and x.isfinite().all())
    aug = out["pixels_aug"]
    t = len(batch)
    assert aug.shape == (*x.shape[: t + 1], len(sigmas), *x.shape[t + 1 :])
    assert aug.dtype == x.dtype
    assert torch.equal(out["pixels"], x)
    for k in range(len(sigmas)):
        copy = aug.select(t + 1, k)
        assert torch.equal(copy.select(t, 0), x.select(t, 0))  # s_0 kept as is
        if x.shape[t] > 1:
            moved = (x.narrow(t, 1, x.shape[t] - 1) != x.narrow(t, 0, x.shape[t] - 1)).any(
                t + 1, keepdim=True
            )
            kept = ~moved if region == "moving" else moved  # the pixels left unblurred
            later, later_x = copy.narrow(t, 1, x.shape[t] - 1), x.narrow(t, 1, x.shape[t] - 1)
            kept = kept.expand_as(later)
            assert torch.equal(later[kept], later_x[kept])


@pytest.fixture(scope="module")
def small_ensemble():
    return RewardEnsemble(
        (3, 16, 16), num_members=2, encoder="drq", precision="float32", feature_dim=8, hidden_dim=8
    )


LOSS_FAULTS = {
    "no pairs": lambda td: td[:0],
    "no steps": lambda td: td.set("segments", td["segments"][:, :, :0]),
    "one segment": lambda td: td.set("segments", td["segments"][:, :1]),
    "small frames": lambda td: td.set(("segments", "pixels"), td["segments", "pixels"][..., :12]),
    "int64 frames": lambda td: td.set(("segments", "pixels"), td["segments", "pixels"].long()),
    "bool frames": lambda td: td.set(("segments", "pixels"), td["segments", "pixels"] > 0),
    "nan frame": lambda td: td.set(
        ("segments", "pixels"),
        td["segments", "pixels"].float().index_fill(-1, torch.tensor([0]), float("nan")),
    ),
    "nan label": lambda td: td.set(
        "label", td["label"].double().index_fill(0, torch.tensor([0]), float("nan"))
    ),
    "label below 0": lambda td: td.set("label", td["label"] - 1.5),
    "label above 1": lambda td: td.set("label", td["label"] + 1.5),
    "label [B, 2]": lambda td: td.set("label", td["label"].unsqueeze(-1).expand(-1, 2).clone()),
    "no label": lambda td: td.exclude("label"),
    "no pixels": lambda td: td.exclude(("segments", "pixels")),
}


@FUZZ
@given(
    pairs=st.integers(1, 3),
    steps=st.integers(1, 3),
    float_pixels=st.booleans(),
    labels=st.lists(st.sampled_from([0.0, 0.5, 1.0, 0.3]), min_size=3, max_size=3),
    label_dtype=st.sampled_from([torch.float32, torch.float64, torch.int64]),
    fault=st.sampled_from([None] * len(LOSS_FAULTS) + sorted(LOSS_FAULTS)),
    augment=st.booleans(),
)
def test_preference_loss_gives_a_clear_error_or_a_finite_loss(
    small_ensemble, pairs, steps, float_pixels, labels, label_dtype, fault, augment
):
    pixels = torch.randint(0, 256, (pairs, 2, steps, 3, 16, 16), dtype=torch.uint8)
    td = TensorDict(
        segments=TensorDict(
            pixels=pixels.float() / 255 if float_pixels else pixels,
            batch_size=[pairs, 2, steps],
        ),
        label=torch.tensor(labels[:pairs]).to(label_dtype),
        batch_size=[pairs],
    )
    if fault is not None:
        td = LOSS_FAULTS[fault](td)
    loss = PreferenceLoss(small_ensemble, augment=MotionMaskAugment() if augment else None)
    try:
        out = loss(td)
    except Exception as err:
        assert_clear(err)
        assert fault is not None, "a valid batch was refused"
        return
    event("accepted")
    assert fault is None, f"accepted a batch with {fault}"
    assert torch.isfinite(out["loss_ce"]) and out["loss_ce"] >= 0
    assert torch.isfinite(out["loss_inv"]) and out["loss_inv"] >= 0


def directory_digest(path: Path) -> str:
    digest = hashlib.sha256()
    for file in sorted(p for p in path.rglob("*") if p.is_file() and p.name != "lock"):
        digest.update(file.relative_to(path).as_posix().encode())
        digest.update(file.read_bytes())
    return digest.hexdigest()


def numbered_pairs(first: int, n: int, steps: int = 2) -> TensorDict:
    seq = torch.arange(first, first + n)
    pixels = (seq % 251).view(n, 1, 1, 1, 1, 1).expand(n, 2, steps, 1, 4, 4).to(torch.uint8)
    return TensorDict(
        segments=TensorDict(pixels=pixels.clone(), batch_size=[n, 2, steps]),
        label=(seq % 3).float() / 2,
        seq=seq,
        batch_size=[n],
    )


SPOILS = {
    "nan label": lambda td: td.set("label", td["label"].clone().fill_(float("nan"))),
    "label above 1": lambda td: td.set("label", td["label"] + 2),
    "int label": lambda td: td.set("label", td["label"].long()),
    "no label": lambda td: td.exclude("label"),
    "longer segments": lambda td: numbered_pairs(int(td["seq"][0]), td.batch_size[0], steps=3),
    "missing entry": lambda td: td.exclude("seq"),
    "extra entry": lambda td: td.set("annotator", torch.zeros(td.batch_size[0])),
    "float seq": lambda td: td.set("seq", td["seq"].float()),
    "no batch": lambda td: td[0],
    "too many": lambda td: numbered_pairs(0, 7),
}


class BufferMachine(RuleBasedStateMachine):
    """Random appends (valid and spoiled), reopenings and samples against a list model."""

    capacity = 5

    def __init__(self) -> None:
        super().__init__()
        self.root = Path(tempfile.mkdtemp(prefix="fuzz-buffer-"))
        self.spare = 2
        self.buffer = PreferenceBuffer(self.root, capacity=self.capacity, sync=False, spare=2)
        self.model: list[int] = []  # the committed sequence numbers
        self.next_seq = 0

    def teardown(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    @rule(n=st.integers(1, 5))
    def append(self, n: int) -> None:
        seqs = self.buffer.extend(numbered_pairs(self.next_seq, n))
        assert seqs.tolist() == list(range(len(self.model) and self.next_seq, self.next_seq + n))
        self.model = (self.model + list(range(self.next_seq, self.next_seq + n)))[-self.capacity :]
        self.next_seq += n

    @precondition(lambda self: self.next_seq > 0)  # the layout is fixed by a first append
    @rule(n=st.integers(1, 3), spoil=st.sampled_from(sorted(SPOILS)))
    def refused_append(self, n: int, spoil: str) -> None:
        before = directory_digest(self.root)
        with pytest.raises(CLEAR) as err:
            self.buffer.extend(SPOILS[spoil](numbered_pairs(self.next_seq, n)))
        assert str(err.value).strip()
        assert directory_digest(self.root) == before, f"a refused append ({spoil}) wrote"

    @rule()
    def reopen(self) -> None:
        self.buffer = PreferenceBuffer(self.root, sync=False)

    @precondition(lambda self: self.model)
    @rule(k=st.integers(1, 8), seed=st.integers(0, 100))
    def sample(self, k: int, seed: int) -> None:
        drawn = self.buffer.sample(k, generator=torch.Generator().manual_seed(seed))
        assert set(drawn["seq"].tolist()) <= set(self.model)
        expected = numbered_pairs(0, self.next_seq)[drawn["seq"]]
        assert torch.equal(drawn["segments", "pixels"], expected["segments", "pixels"])
        assert torch.equal(drawn["label"], expected["label"])

    @invariant()
    def holds_exactly_the_committed_pairs(self) -> None:
        assert len(self.buffer) == len(self.model)
        if self.model:
            assert self.buffer[:]["seq"].tolist() == self.model


BufferMachine.TestCase.settings = settings(max_examples=25, stateful_step_count=12, deadline=None)
test_preference_buffer_under_random_call_orders = BufferMachine.TestCase
