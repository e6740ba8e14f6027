"""A policy's evaluation on the env's true reward, and the frames of one rollout."""

from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase, ExplorationType, set_exploration_type


@torch.no_grad()
def evaluate_policy(
    env: EnvBase,
    policy: TensorDictModuleBase,
    episodes: int,
    terminates_at_goal: bool = False,
    seed: int | None = None,
) -> dict[str, float]:
    """Mean true return and success rate of the deterministic policy over ``episodes``.

    Success is the env's ``success`` flag (Meta-World) or, with ``terminates_at_goal``,
    termination before the time limit (MountainCar's flag: ``TERMINATES_AT_GOAL``).

    With ``seed``, the env is seeded before the first episode, so every evaluation (of any
    policy, run or arm) starts from the same ``episodes`` start states: their differences
    are the policies', not the starts' (common random numbers). That matters where the start
    decides much of the return: a quadruped-walk episode that starts upside down scores
    under 30 with random actions, one that starts upright about 500.

    Args:
        env: the evaluation env (its own seed, apart from the training env's).
        policy: the policy, run in ``ExplorationType.DETERMINISTIC``.
        episodes: episodes to average over.
        terminates_at_goal: whether a terminated episode is a success.
        seed: seeds the env's starts before the first episode; None continues the env's
            stream (each evaluation sees new starts).

    Returns:
        ``{"eval/return": ...}``, and ``"eval/success"`` where success is defined.

    Examples:
        >>> from torchrl.envs import GymEnv
        >>> env = GymEnv("MountainCarContinuous-v0")
        >>> still = lambda td: td.set("action", torch.zeros(1))
        >>> evaluate_policy(env, still, episodes=1, terminates_at_goal=True)
        {'eval/return': 0.0, 'eval/success': 0.0}
        >>> push = lambda td: td.set("action", torch.ones(1))
        >>> a = evaluate_policy(env, push, episodes=2, seed=5)
        >>> a == evaluate_policy(env, push, episodes=2, seed=5)  # the same two starts
        True
    """
    returns, successes = [], []
    if seed is not None:
        env.set_seed(seed)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            rollout = env.rollout(10_000, policy, break_when_any_done=True)
            returns.append(rollout["next", "reward"].sum().item())
            if ("next", "success") in rollout.keys(True):
                successes.append(float(rollout["next", "success"].max() > 0))
            elif terminates_at_goal:
                successes.append(float(rollout["next", "terminated"].any()))
    out = {"eval/return": sum(returns) / len(returns)}
    if successes:
        out["eval/success"] = sum(successes) / len(successes)
    return out


@torch.no_grad()
def rollout_frames(
    env: EnvBase, policy: TensorDictModuleBase, max_steps: int, frame_stack: int = 1
) -> torch.Tensor:
    """The frames of one deterministic episode, its first included: ``[T + 1, C, H, W]``.

    Of a stack of ``frame_stack`` frames (``CatFrames`` along channels) only the newest
    is kept, so a video shows each frame once.

    Examples:
        >>> from torchrl_pref.envs import make_env
        >>> env = make_env("mountaincar", size=48, max_steps=5)
        >>> still = lambda td: td.set("action", torch.zeros(1))
        >>> rollout_frames(env, still, max_steps=10).shape
        torch.Size([6, 3, 48, 48])
    """
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rollout = env.rollout(max_steps, policy, break_when_any_done=True)
    pixels = torch.cat([rollout["pixels"][:1], rollout["next", "pixels"]]).cpu()
    return pixels[:, -(pixels.shape[1] // frame_stack) :]
