"""The slot-for-slot contract of the SAC buffer and the trajectory store (data/steps.py)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer

from torchrl_pref import TrajectoryStore
from torchrl_pref.data.steps import (
    attach_policy_frames,
    reached_goal,
    segment_steps,
    streams_and_steps,
    transitions,
)


def collected(envs: int = 2, steps: int = 3, success: bool = False) -> TensorDict:
    """A collector's ``[envs, T]`` batch whose every entry says which step it is: env ``e``'s
    step ``t`` has observation ``10 e + t``, frames filled with it (the next: plus 100)."""
    ident = (10 * torch.arange(envs)[:, None] + torch.arange(steps)[None, :]).float()
    frame = ident.to(torch.uint8)[..., None, None, None].expand(envs, steps, 1, 2, 2)
    flags = torch.zeros(envs, steps, 1, dtype=torch.bool)
    data = {
        "pixels": frame.clone(),
        "observation": ident[..., None].expand(envs, steps, 2).clone(),
        "action": ident[..., None] / 100,
        "is_init": flags.clone(),
        ("next", "pixels"): (frame + 100).clone(),
        ("next", "observation"): (ident[..., None] + 0.5).expand(envs, steps, 2).clone(),
        ("next", "reward"): ident[..., None].clone(),
        ("next", "done"): flags.clone(),
        ("next", "terminated"): flags.clone(),
        ("next", "truncated"): flags.clone(),
    }
    if success:
        data["next", "success"] = torch.zeros(envs, steps, 1)
    return TensorDict(data, batch_size=[envs, steps])


def test_slot_i_of_the_buffer_is_slot_i_of_the_store_across_batches_and_wrapping():
    """Two batches of 2 envs x 3 steps into capacity 8 (the second wraps): every slot of the
    SAC buffer holds the step whose frame the store's same slot holds."""
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(8), batch_size=4)
    store = TrajectoryStore(capacity=8)
    first = 0
    for offset in (0, 50):
        batch = collected()
        batch["observation"] += offset
        batch["pixels"] += offset
        streams, data = streams_and_steps(batch)
        store.extend(segment_steps(streams, first_step=first))
        rb.extend(transitions(data))
        first += data.numel()
    assert len(rb) == len(store) == 8
    buffered = rb.storage.get(torch.arange(8))
    stored = store.storage.get(torch.arange(8))
    assert torch.equal(buffered["observation"][:, 0], stored["pixels"][:, 0, 0, 0].float())
    assert torch.equal(buffered["observation"], stored["observation"])
    # time-major (env 0's step t, then env 1's), the second batch wrapping over slots 0-3
    assert buffered["observation"][:, 0].tolist() == [51, 61, 52, 62, 2, 12, 50, 60]


def test_transitions_keep_no_reward_frame_and_zero_the_learned_reward():
    data = streams_and_steps(collected())[1]
    steps = transitions(data)
    assert "pixels" not in steps and ("next", "pixels") not in steps.keys(True)
    assert torch.equal(steps["true_reward"], data["next", "reward"])
    assert not steps["next", "reward"].any()  # the learned reward is written after a round


def test_a_pixel_policy_keeps_the_other_frame_of_the_transition():
    """The store holds the reward's frame; the buffer keeps the transition's other one."""
    data = streams_and_steps(collected())[1]
    before = transitions(data, ("pixels",), pixels=True)
    assert torch.equal(before["next", "pixels"], data["next", "pixels"])
    assert "pixels" not in before
    after = transitions(data, ("next", "pixels"), pixels=True)
    assert torch.equal(after["pixels"], data["pixels"])
    assert ("next", "pixels") not in after.keys(True)


def test_the_state_entropy_features_are_the_encoder_s_of_the_frame_after_the_action():
    data = streams_and_steps(collected())[1]
    steps = transitions(data, entropy_encoder=lambda frames: frames.flatten(1).float().mean(1))
    assert steps["next", "entropy_features"].tolist() == [
        float(v) for v in data["next", "pixels"][:, 0, 0, 0]
    ]
    assert not steps["next", "entropy_features"].requires_grad


def test_segment_steps_keep_the_reward_s_frame_and_the_state_beside_it():
    streams, _ = streams_and_steps(collected())
    before = segment_steps(streams, first_step=10)
    assert torch.equal(before["pixels"], streams["pixels"])
    assert torch.equal(before["observation"], streams["observation"])
    after = segment_steps(streams, first_step=10, store_frame=("next", "pixels"))
    assert torch.equal(after["pixels"], streams["next", "pixels"])
    assert torch.equal(after["observation"], streams["next", "observation"])
    assert before["step_id"].tolist() == [[10, 12, 14], [11, 13, 15]]
    one_env = segment_steps(streams[0], first_step=4)
    assert one_env["step_id"].tolist() == [4, 5, 6]
    assert torch.equal(before["true_reward"], streams["next", "reward"].squeeze(-1))


def test_the_goal_is_meta_world_s_success_where_there_is_one_else_termination():
    batch = collected(success=True)
    batch["next", "terminated"][0, 1] = True
    batch["next", "success"][1, 2] = 1.0
    assert reached_goal(batch).nonzero().tolist() == [[1, 2]]
    del batch["next", "success"]
    assert reached_goal(batch).nonzero().tolist() == [[0, 1]]


def test_a_pixel_policy_s_sample_gets_its_frame_from_the_store_by_slot():
    store = TrajectoryStore(capacity=8)
    streams, _ = streams_and_steps(collected())
    store.extend(segment_steps(streams, first_step=0, store_frame=("next", "pixels")))
    batch = TensorDict({"index": torch.tensor([5, 0])}, batch_size=[2])
    out = attach_policy_frames(batch, store, ("next", "pixels"), device="cpu")
    # slot 5 is env 1's step 2 (time-major), slot 0 env 0's step 0; next frames: + 100
    assert out["next", "pixels"][:, 0, 0, 0].tolist() == [112, 100]
    assert out["next", "pixels"].dtype == torch.uint8
