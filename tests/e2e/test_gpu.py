"""The CUDA paths, end to end: skipped where there is no GPU (``pytest -m gpu`` on one).

Each test runs what a CPU never reaches by itself: ``precision="auto"`` resolved on a
GPU (during training, and on a first forward inside ``torch.no_grad()``), the
augmentation's PyTorch kernel on CUDA against the CPU's Numba kernel on the same
frames and random draws, relabelling and the ``LearnedReward`` transform with the
ensemble on the GPU, and a tiny recipe run with ``device=cuda`` whose saved reward
model then runs on the CPU. docs/hardware_branches.md lists the CPU-side tests that
force each of these branches' decisions without a GPU.
"""

from __future__ import annotations

import math

import pytest
import torch
import yaml
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from tests._envs import MovingSquareEnv, textured_background
from tests._hardware import twin_in
from tests._synthetic import collected_steps, labelled_square_pairs
from torchrl_pref import (
    LearnedReward,
    MotionMaskAugment,
    PreferenceLoss,
    RewardEnsemble,
    RewardTrainer,
    TrajectoryStore,
    ensemble_rewards,
    relabel,
)
from torchrl_pref.data.steps import segment_steps, transitions
from torchrl_pref.feedback import member_preference_probs
from torchrl_pref.transforms.perturbations import ColourJitter, GaussianBlur, RandomOverlay

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA"),
]

DEVICE = "cuda"
RESOLVED = ("float32", "bfloat16")


def tolerance(precision: str, same_device: bool) -> float:
    """Rewards (tanh-bounded) of one net on two devices or batchings: bf16 rounds at 8 bits."""
    if precision == "bfloat16":
        return 1e-3 if same_device else 3e-2
    return 1e-5 if same_device else 2e-3  # cuDNN's float32 convolutions may be TF32


def fresh_ensemble(frame_shape, action_dim=0, seed=0, **kwargs) -> RewardEnsemble:
    """An untrained ``precision="auto"`` ensemble on the GPU: nothing resolved it yet."""
    torch.manual_seed(seed)
    ensemble = RewardEnsemble(frame_shape, action_dim=action_dim, num_members=2, **kwargs)
    return ensemble.to(DEVICE).eval()


# ------------------------------------------------------------------ reward learning
def test_an_auto_ensemble_trains_on_cuda_with_the_augmentation():
    """RewardTrainer + PreferenceLoss (MotionMaskAugment inside, on the GPU's frames):
    auto resolves on the GPU, the weights stay float32 there, the held-out pairs are
    ranked, and a CPU copy in the same precision gives the same rewards."""
    ensemble = fresh_ensemble((3, 36, 36), feature_dim=64, hidden_dim=32)
    train = labelled_square_pairs(96, steps=6, size=36, square=6, seed=0)
    heldout = labelled_square_pairs(96, steps=6, size=36, square=6, seed=1)
    loss = PreferenceLoss(ensemble, augment=MotionMaskAugment(), lambda_inv=0.6)
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=1e-3)
    trainer = RewardTrainer(
        loss, optimizer, batch_pairs=16, max_epochs=12, stop_accuracy=None, seed=0
    )
    metrics = trainer.train(train)
    chosen = ensemble.compute_precision()
    assert chosen in RESOLVED
    assert metrics["reward/epochs"] == 12
    for name in ("reward/loss_ce", "reward/loss_inv", "reward/accuracy", "reward/accuracy_aug"):
        assert math.isfinite(metrics[name]), name
    assert all(p.device.type == "cuda" and p.dtype == torch.float32 for p in ensemble.parameters())
    probs = member_preference_probs(ensemble, heldout).mean(-1)  # on the CPU
    decided = heldout["label"] != 0.5
    right = ((probs > 0.5).float() == heldout["label"])[decided].float().mean().item()
    assert right > 0.75, f"held-out accuracy {right:.2f} in {chosen} on the GPU"
    frames = heldout["segments", "pixels"][:8].reshape(-1, 3, 36, 36)
    with torch.no_grad():
        on_gpu = ensemble(frames.to(DEVICE)).cpu()
        on_cpu = twin_in(ensemble, chosen).cpu()(frames)
    torch.testing.assert_close(on_gpu, on_cpu, rtol=0, atol=tolerance(chosen, same_device=False))


# ------------------------------------------------------------------ relabelling
def test_relabel_under_no_grad_with_a_fresh_auto_ensemble_on_cuda():
    """The SAC buffer on the GPU, the frames in the CPU store, 150 steps into 100 slots:
    the first relabelling resolves auto inside no_grad, and writes every slot's reward
    (its own frame's, on the GPU) as the ensemble gives it."""
    ensemble = fresh_ensemble((1, 16, 16), action_dim=1, encoder="drq", feature_dim=8)
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100, device=DEVICE), batch_size=8)
    store = TrajectoryStore(capacity=100)
    data = collected_steps(150)
    for part in (slice(0, 80), slice(80, 150)):
        rb.extend(transitions(data[part]))
        store.extend(segment_steps(data[part], first_step=part.start))
    with torch.no_grad():
        _, stats = relabel(rb, store, ensemble)
        assert not torch.is_grad_enabled()
    chosen = ensemble.compute_precision()
    assert chosen in RESOLVED and stats is None
    written = rb[:]["next", "reward"]
    assert written.device.type == "cuda" and written.shape == (100, 1) and len(rb) == 100
    order = torch.cat([torch.arange(100, 150), torch.arange(50, 100)])  # slot -> step
    steps = data[order]
    with torch.no_grad():
        expected = ensemble(steps["pixels"].to(DEVICE), steps["action"].to(DEVICE)).mean(-1)
    torch.testing.assert_close(
        written.squeeze(-1), expected, rtol=0, atol=tolerance(chosen, same_device=True)
    )
    on_cpu = ensemble_rewards(twin_in(ensemble, chosen).cpu(), steps)
    torch.testing.assert_close(
        written.squeeze(-1).cpu(), on_cpu, rtol=0, atol=tolerance(chosen, same_device=False)
    )


def test_learned_reward_under_no_grad_with_a_fresh_auto_ensemble_on_cuda():
    """An env on the GPU steps under no_grad (as a collector does): the transform resolves
    auto there and writes the rescaled reward on the env's device; as a replay buffer's
    transform on GPU transitions, the same."""
    stats = (0.25, 3.0)
    ensemble = fresh_ensemble((3, 36, 36), action_dim=2, seed=2, feature_dim=32, hidden_dim=16)
    env = TransformedEnv(MovingSquareEnv(size=36, device=DEVICE), LearnedReward(ensemble, stats))
    env.set_seed(0)
    with torch.no_grad():
        rollout = env.rollout(6)
    chosen = ensemble.compute_precision()
    assert chosen in RESOLVED
    reward = rollout["next", "reward"]
    assert reward.device.type == "cuda" and reward.dtype == torch.float32
    assert reward.shape == (6, 1)
    with torch.no_grad():
        raw = ensemble(rollout["pixels"], rollout["action"]).mean(-1, keepdim=True)
    expected = (raw - stats[0]) / stats[1]
    atol = tolerance(chosen, same_device=True)
    torch.testing.assert_close(reward, expected, rtol=0, atol=atol)
    transitions_ = rollout.select("pixels", "action").clone()
    assert transitions_.device.type == "cuda"
    with torch.no_grad():
        out = LearnedReward(ensemble, stats)(transitions_)["next", "reward"]
    assert out.device.type == "cuda"
    torch.testing.assert_close(out, expected, rtol=0, atol=atol)
    check_env_specs(env)


# ------------------------------------------------------------------ the augmentation
CHAINS = {
    "moving blur (the paper)": None,
    "static blur + jitter + overlay": {
        "static": [GaussianBlur(), ColourJitter(), RandomOverlay(alpha=0.5)]
    },
}


def square_segments(dtype, batch=3, steps=8, size=32) -> TensorDict:
    frames = []
    for b in range(batch):
        clip = textured_background(size, size, 3, seed=b).expand(steps, 3, size, size).clone()
        for t in range(steps):
            clip[t, :, 8:14, 4 + t : 10 + t] = 255
        frames.append(clip)
    td = TensorDict(pixels=torch.stack(frames).to(dtype), batch_size=[batch, steps])
    td["is_init"] = torch.zeros(batch, steps, dtype=torch.bool)
    td["is_init"][:, 5] = True  # an episode starts inside the segment
    return td


def augmented(td, chain, first_frame, backend="auto") -> TensorDict:
    torch.manual_seed(0)  # the jitter and the overlay draw from torch's CPU generator
    kwargs = {} if chain is None else {"perturbations": chain}
    aug = MotionMaskAugment(mask_key="m", backend=backend, first_frame=first_frame, **kwargs)
    return aug(td.clone())


@pytest.mark.parametrize("first_frame", ["keep", "static"])
@pytest.mark.parametrize("chain", CHAINS.values(), ids=CHAINS.keys())
@pytest.mark.parametrize("dtype", [torch.uint8, torch.float32])
def test_the_augmentation_on_cuda_matches_the_cpu_kernel(dtype, chain, first_frame):
    """``auto`` on CUDA frames is the PyTorch kernel (on the GPU); it gives the Numba
    kernel's mask exactly and its frames within a rounding (the blur in IEEE float32)."""
    frames = square_segments(dtype)
    cpu = augmented(frames, chain, first_frame, backend="numba")
    for backend in ("auto", "torch"):
        gpu = augmented(frames.to(DEVICE), chain, first_frame, backend=backend)
        assert gpu["pixels_aug"].device.type == gpu["m"].device.type == "cuda"
        assert gpu["pixels_aug"].dtype == dtype
        assert torch.equal(gpu["m"].cpu(), cpu["m"])
        diff = (gpu["pixels_aug"].cpu().double() - cpu["pixels_aug"].double()).abs().max()
        assert diff <= (1 if dtype == torch.uint8 else 1e-3), (backend, diff.item())


def test_the_numba_backend_refuses_cuda_frames():
    with pytest.raises(ValueError, match="CPU tensors only"):
        MotionMaskAugment(backend="numba")(square_segments(torch.uint8).to(DEVICE))


# ------------------------------------------------------------------ the recipe
def test_a_tiny_recipe_run_on_cuda_saves_a_reward_that_runs_on_the_cpu(tmp_path):
    """recipes/pebble_aug.py at the smoke tests' size with ``device=cuda``: it finishes,
    auto resolved on the GPU, and its saved reward model loads and rewards on the CPU
    (as any TorchRL pipeline there would) as it does on the GPU."""
    from tests.recipes.test_pebble_aug import read_scalar, run_recipe

    run_dir = run_recipe(tmp_path, "device=cuda", "reward.precision=auto", "reward.normalise=true")
    summary = yaml.safe_load((run_dir / "summary.yaml").read_text())
    assert summary["frames"] == 400 and summary["labels"] == 16
    assert summary["reward_precision"] in RESOLVED
    for name in ("reward/loss_ce", "reward/loss_inv", "reward/accuracy"):
        assert all(math.isfinite(v) for v in read_scalar(run_dir, name)), name
    on_cpu = LearnedReward.load(run_dir / "reward_model", map_location="cpu")
    on_gpu = LearnedReward.load(run_dir / "reward_model", map_location=DEVICE)
    ensemble = on_cpu.ensemble
    gen = torch.Generator().manual_seed(0)
    steps = TensorDict(
        pixels=torch.randint(0, 256, (6, *ensemble.frame_shape), generator=gen, dtype=torch.uint8),
        action=torch.rand(6, ensemble.action_dim, generator=gen) * 2 - 1,
        batch_size=[6],
    )
    with torch.no_grad():
        cpu_reward = on_cpu(steps.clone())["next", "reward"]
        gpu_reward = on_gpu(steps.clone().to(DEVICE))["next", "reward"]
    assert gpu_reward.device.type == "cuda" and torch.isfinite(cpu_reward).all()
    precisions = {on_cpu.ensemble.compute_precision(), on_gpu.ensemble.compute_precision()}
    loosest = "bfloat16" if "bfloat16" in precisions else "float32"
    scale = on_cpu.stats[1] if on_cpu.stats else 1.0  # normalised rewards: differences / std
    atol = tolerance(loosest, same_device=False) / scale
    torch.testing.assert_close(gpu_reward.cpu(), cpu_reward, rtol=0, atol=atol)
