"""Reward-ensemble throughput: training and relabelling frames/s, side by side in one process.

Run by hand: ``python benchmarks/reward.py [--members 3 --size 84 --channels 3]``;
``--quick --check`` is the smallest case, which exits 1 when ``precision="auto"``
picked a precision 1.5x slower than the other (CI runs it under the AVX2 limits,
``ONEDNN_MAX_CPU_ISA=AVX2 ATEN_CPU_CAPABILITY=avx2``).

Rows (uint8 frames, a 1-D action, Nature-CNN members), each timed here, on this CPU:

* ``reference``: what B-Pref does: fp32, contiguous NCHW, a Python loop over
  members, every member on one large batch;
* ``RewardEnsemble`` with ``channels_last`` in float32 and in ``bfloat16`` autocast,
  and with ``precision="auto"`` (the row says what it chose);
* ``vmap``: the members stacked with ``torch.func`` and run under ``vmap``
  (tensordict's ``EnsembleModule`` does the same).

bf16 is several times faster than float32 on a CPU with native bf16 (AMX) and several
times slower on one without (AVX2 only), so the figures hold for the CPU kind printed
first. Training is forward + backward + Adam step of the Bradley-Terry loss on pairs
of segments of distinct frames (no deduplication to gain); frames/s counts frames
seen per member. Relabelling is a no-grad forward over a buffer of frames. The last
lines give the augmentation's share of one ``PreferenceLoss`` training step with
``MotionMaskAugment`` on.
"""

from __future__ import annotations

import argparse
import copy
import sys
import time

import torch
from tensordict import TensorDict
from torch.func import functional_call, stack_module_state

from torchrl_pref import MotionMaskAugment, PreferenceLoss, RewardEnsemble
from torchrl_pref.modules.precision import cpu_capability, cpu_model, native_bf16


def timed(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def pairs(batch: int, steps: int, size: int, channels: int = 3, seed: int = 0) -> TensorDict:
    gen = torch.Generator().manual_seed(seed)
    frames = torch.randint(
        0, 256, (batch, 2, steps, channels, size, size), generator=gen, dtype=torch.uint8
    )
    frames[..., : size // 2, :] = frames[:, :, :1, :, : size // 2, :]  # a static upper half
    return TensorDict(
        segments=TensorDict(
            pixels=frames,
            action=torch.rand(batch, 2, steps, 1, generator=gen),
            batch_size=[batch, 2, steps],
        ),
        label=torch.randint(0, 2, (batch,), generator=gen).float(),
        batch_size=[batch],
    )


def train_step_fn(ensemble: RewardEnsemble, data: TensorDict, augment=None):
    loss = PreferenceLoss(ensemble, augment=augment)
    optim = torch.optim.Adam(ensemble.parameters(), lr=3e-4)

    def step():
        out = loss(data)
        optim.zero_grad()
        (out["loss_ce"] + out["loss_inv"]).backward()
        optim.step()

    return step


def vmap_train_step_fn(ensemble: RewardEnsemble, data: TensorDict):
    members = list(ensemble.members)
    params, buffers = stack_module_state(members)
    params = {k: v.detach().requires_grad_() for k, v in params.items()}
    base = copy.deepcopy(members[0]).to("meta")
    optim = torch.optim.Adam(params.values(), lr=3e-4)
    frames = data["segments", "pixels"]
    action = data["segments", "action"]
    label = data["label"]

    def member(p, b, x, a):
        return functional_call(base, (p, b), (x, a))

    def step():
        x = frames.reshape(-1, *frames.shape[-3:]).float().div_(255)
        a = action.reshape(-1, 1)
        r = torch.vmap(member, in_dims=(0, 0, None, None))(params, buffers, x, a)  # [E, N]
        r = r.view(len(members), *frames.shape[:3]).sum(-1)
        logits = r[:, :, 1] - r[:, :, 0]
        loss = (
            torch.nn.functional.binary_cross_entropy_with_logits(
                logits, label.expand_as(logits), reduction="none"
            )
            .mean(1)
            .sum()
        )
        optim.zero_grad()
        loss.backward()
        optim.step()

    return step


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--members", type=int, default=3)
    parser.add_argument("--pairs", type=int, default=4, help="pairs per training step")
    parser.add_argument("--steps", type=int, default=16, help="segment length")
    parser.add_argument("--size", type=int, default=84, help="frames are size x size")
    parser.add_argument("--channels", type=int, default=3, help="3: RGB, 1: grey")
    parser.add_argument("--relabel-frames", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--quick", action="store_true", help="the smallest case: 1 member, 48x48 grey, 2 pairs"
    )
    parser.add_argument(
        "--check", action="store_true", help="exit 1 if auto's pick is 1.5x slower than the other"
    )
    args = parser.parse_args()
    if args.quick:
        args.members, args.pairs, args.steps, args.size, args.channels = 1, 2, 16, 48, 1
        args.relabel_frames, args.repeats = 512, 2
    size, channels = args.size, args.channels
    shape = (channels, size, size)
    data = pairs(args.pairs, args.steps, size, channels)
    frames_per_step = args.pairs * 2 * args.steps
    print(
        f"CPU: {cpu_model()}, capability {cpu_capability()}, native bf16 "
        f"{native_bf16('cpu')}; torch {torch.__version__}, threads {torch.get_num_threads()}"
    )
    print(
        f"{args.members} members, frames {channels}x{size}x{size}, {frames_per_step} frames "
        f"per training step ({args.pairs} pairs x 2 x {args.steps})"
    )
    auto = RewardEnsemble(shape, action_dim=1, num_members=1).compute_precision()
    configs = {
        "reference (fp32, NCHW)": dict(precision="float32", channels_last=False),
        "channels_last fp32": dict(precision="float32", channels_last=True),
        "channels_last bf16": dict(precision="bfloat16", channels_last=True),
        f"auto (chose {auto})": dict(precision="auto", channels_last=True),
    }
    relabel = torch.randint(0, 256, (args.relabel_frames, *shape), dtype=torch.uint8)
    relabel_action = torch.rand(args.relabel_frames, 1)
    results = {}
    for name, kwargs in configs.items():
        torch.manual_seed(0)
        ensemble = RewardEnsemble(shape, action_dim=1, num_members=args.members, **kwargs)
        train = timed(train_step_fn(ensemble, data), args.repeats)

        @torch.no_grad()
        def infer(ensemble=ensemble):
            for chunk in range(0, args.relabel_frames, 256):
                ensemble(relabel[chunk : chunk + 256], relabel_action[chunk : chunk + 256])

        inference = timed(infer, args.repeats)
        # per member: every member trains on (and relabels) every frame
        results[name] = (
            args.members * frames_per_step / train,
            args.members * args.relabel_frames / inference,
        )
    if not args.quick:
        torch.manual_seed(0)
        vm = RewardEnsemble(shape, action_dim=1, num_members=args.members, channels_last=False)
        vmap_time = timed(vmap_train_step_fn(vm, data), args.repeats)
        results["vmap (fp32, NCHW)"] = (args.members * frames_per_step / vmap_time, float("nan"))

    ref_train, ref_infer = results["reference (fp32, NCHW)"]
    print(
        f"{'config':26s} {'train frames/s/member':>22s} {'ratio':>7s} "
        f"{'relabel frames/s/member':>24s} {'ratio':>7s}"
    )
    for name, (train_rate, infer_rate) in results.items():
        print(
            f"{name:26s} {train_rate:22.0f} {train_rate / ref_train:6.2f}x "
            f"{infer_rate:24.0f} {infer_rate / ref_infer:6.2f}x"
        )
    fp32, bf16 = results["channels_last fp32"][0], results["channels_last bf16"][0]
    picked, other = (bf16, fp32) if auto == "bfloat16" else (fp32, bf16)
    print(
        f"auto chose {auto}: training bf16/fp32 speed {bf16 / fp32:.2f}x; "
        f"the pick runs at {picked / other:.2f}x the other"
    )

    if not args.quick:
        # Augmentation's share of one PreferenceLoss step (default ensemble settings).
        torch.manual_seed(0)
        ensemble = RewardEnsemble(shape, action_dim=1, num_members=args.members)
        augment = MotionMaskAugment()
        with_aug = timed(train_step_fn(ensemble, data, augment), args.repeats)
        segments = data["segments"].reshape(-1, args.steps)
        aug_only = timed(lambda: augment(segments.select("pixels").clone(False)), args.repeats)
        print(
            f"augmentation (K={augment.num_copies}): {aug_only * 1e3:.1f} ms of a "
            f"{with_aug * 1e3:.1f} ms training step = {aug_only / with_aug:.1%}"
        )
        fastest = max(r[1] for r in results.values() if r[1] == r[1])
        print(
            f"relabel through all {args.members} members: {fastest / args.members:.0f} frames/s, "
            f"a 100k-frame buffer in {1e5 * args.members / fastest:.1f} s"
        )
    if args.check and picked * 1.5 < other:
        print(f"FAIL: auto's pick ({auto}) is {other / picked:.1f}x slower than the other")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
