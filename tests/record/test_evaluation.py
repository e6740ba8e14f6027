"""A policy's evaluation and rollout frames (torchrl_pref.record.evaluation)."""

import torch

from torchrl_pref.envs import TERMINATES_AT_GOAL, make_env
from torchrl_pref.record import evaluate_policy, rollout_frames


def still(td):
    return td.set("action", torch.zeros(1))


def swing(td):
    """Push the way the car moves: bang-bang energy pumping, at the flag within ~150 steps."""
    velocity = td["observation"][..., 1:2]
    return td.set("action", torch.where(velocity >= 0, 1.0, -1.0))


def test_a_terminated_episode_is_a_success_where_the_domain_terminates_at_the_goal():
    assert TERMINATES_AT_GOAL == ("mountaincar",)
    env = make_env("mountaincar", pixels=False, seed=0)
    reached = evaluate_policy(env, swing, episodes=2, terminates_at_goal=True)
    assert reached["eval/success"] == 1.0 and reached["eval/return"] > 80
    stayed = evaluate_policy(env, still, episodes=1, terminates_at_goal=True)
    assert stayed == {"eval/return": 0.0, "eval/success": 0.0}  # 999 steps, no fuel
    assert evaluate_policy(env, swing, episodes=1).keys() == {"eval/return"}
    env.close()


def test_the_return_is_the_mean_over_episodes_of_the_true_reward():
    env = make_env("mountaincar", pixels=False, seed=3, max_steps=20)
    pushed = evaluate_policy(env, lambda td: td.set("action", torch.ones(1)), episodes=3)
    assert abs(pushed["eval/return"] - 20 * -0.1) < 1e-4  # -0.1 a^2 per step, no goal
    env.close()


def test_a_seeded_evaluation_starts_every_call_from_the_same_states():
    """``seed``: two evaluations of one policy score alike, whatever ran between them;
    without it each evaluation sees new starts (MountainCar's start position is random)."""
    env = make_env("mountaincar", pixels=False, seed=3)  # swing: the flag's time is the start's
    seeded = evaluate_policy(env, swing, episodes=3, seed=7)
    evaluate_policy(env, still, episodes=2)  # another policy's evaluation in between
    assert evaluate_policy(env, swing, episodes=3, seed=7) == seeded
    assert evaluate_policy(env, swing, episodes=3, seed=8) != seeded
    unseeded = [evaluate_policy(env, swing, episodes=3) for _ in range(2)]
    assert unseeded[0] != unseeded[1]
    env.close()


def test_rollout_frames_start_at_the_reset_and_keep_the_newest_of_a_stack():
    env = make_env("mountaincar", size=32, grayscale=True, frame_stack=3, max_steps=6)
    torch.manual_seed(0)
    frames = rollout_frames(env, swing, max_steps=10, frame_stack=3)
    assert frames.shape == (7, 1, 32, 32) and frames.dtype == torch.uint8
    single = make_env("mountaincar", size=32, grayscale=True, max_steps=6)
    expected = rollout_frames(single, swing, max_steps=10)
    assert torch.equal(frames, expected)  # the same seed, the same episode, frame by frame
    assert not torch.equal(frames[0], frames[-1])  # the car moved
    env.close()
    single.close()
