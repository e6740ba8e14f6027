"""Tests of torchrl_pref.envs: the three domains on pixels."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from torchrl_pref.envs import DOMAINS, make_env


@pytest.fixture(scope="module")
def envs():
    made = {domain: make_env(domain, seed=0) for domain in DOMAINS}
    yield made
    for env in made.values():
        env.close()


@pytest.mark.parametrize("domain", DOMAINS)
def test_specs_and_entries(envs, domain):
    env = envs[domain]
    check_env_specs(env)
    rollout = env.rollout(5)
    assert rollout["pixels"].shape == (5, 3, 84, 84) and rollout["pixels"].dtype == torch.uint8
    assert rollout["observation"].dtype == torch.float32
    assert rollout["next", "reward"].dtype == torch.float32
    for key in ("terminated", "truncated", "done", "is_init", "step_count"):
        assert key in rollout["next"]
    assert rollout["pixels"].float().std() > 5  # a real picture, not a blank frame
    if domain == "sweep_into":
        assert rollout["next", "success"].shape == (5, 1)


def test_interleaved_mujoco_renderers_stay_correct(envs):
    """dm_control and Meta-World share EGL in one thread: neither may blank the other."""
    for _ in range(2):
        for domain in ("quadruped_walk", "sweep_into"):
            frames = envs[domain].rollout(2)["next", "pixels"].float()
            assert frames.std() > 10, f"{domain} rendered a blank frame"


@pytest.mark.parametrize("domain", DOMAINS)
def test_seeding_is_reproducible(domain):
    def run(seed):
        env = make_env(domain, seed=seed)
        torch.manual_seed(123)
        out = env.rollout(4)
        env.close()
        return out

    a, b, c = run(1), run(1), run(2)
    assert torch.equal(a["next", "pixels"], b["next", "pixels"])
    assert torch.equal(a["action"], b["action"])
    assert not torch.equal(a["observation"], c["observation"])


@pytest.mark.parametrize("domain", DOMAINS)
def test_a_seeded_reset_starts_the_same_episodes_again(domain):
    """``env.set_seed(s)`` mid-run: the next episodes start where they did after the last
    ``set_seed(s)``, and apart from each other (Meta-World's MT1 picks the episode's task
    before it passes the seed on: the env seeds that pick first)."""
    env = make_env(domain, seed=3, pixels=False, max_steps=5)

    def starts():
        env.set_seed(11)
        return torch.stack([env.rollout(5)["observation"][0] for _ in range(3)])

    first = starts()
    env.rollout(5)  # the stream moves on between evaluations
    assert torch.equal(first, starts())
    assert not torch.equal(first[0], first[1])
    env.close()


def test_grayscale_and_frame_stack():
    env = make_env("mountaincar", grayscale=True, frame_stack=3, size=64)
    check_env_specs(env)
    rollout = env.rollout(4)
    assert rollout["pixels"].shape == (4, 3, 64, 64)  # 3 stacked grayscale frames
    # stacking: the newest frame of step t is the middle one of step t + 1
    assert torch.equal(rollout["next", "pixels"][:-1, 2], rollout["next", "pixels"][1:, 1])
    env.close()


def test_mountaincar_truncates_at_999_steps():
    env = make_env("mountaincar")
    rollout = env.rollout(1200, policy=lambda td: td.set("action", torch.zeros(1)))
    assert rollout.shape == (999,)
    assert rollout["next", "truncated"][-1] and not rollout["next", "terminated"][-1]
    env.close()


def test_max_steps_truncates_sooner_and_the_next_episode_starts_afresh():
    env = make_env("mountaincar", max_steps=30, episode_reward=True)
    rollout = env.rollout(70, break_when_any_done=False)
    done = rollout["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist()
    assert done == [29, 59]
    assert rollout["next", "truncated"][29] and not rollout["next", "terminated"][29]
    assert rollout["step_count"][30].item() == 0  # the reset after the truncation
    second = rollout["next", "reward"][30:60].sum()
    assert torch.isclose(rollout["next", "episode_reward"][59].squeeze(), second)
    env.close()


def test_bad_options():
    with pytest.raises(ValueError, match="Unknown domain"):
        make_env("cartpole")
    with pytest.raises(ValueError, match="frame_stack"):
        make_env("mountaincar", frame_stack=0)
    for bad in (0, True):
        with pytest.raises(ValueError, match="max_steps must be None or an integer >= 1"):
            make_env("mountaincar", max_steps=bad)


@pytest.mark.parametrize("domain", DOMAINS)
def test_an_env_without_pixels_renders_nothing_and_is_seeded(domain):
    """The evaluation env of a state policy: no frames (8x the steps/s), same seeding rules."""
    first, second = make_env(domain, seed=3, pixels=False), make_env(domain, seed=3, pixels=False)
    assert "pixels" not in first.observation_spec
    actions = torch.rand(20, *first.action_spec.shape) * 2 - 1
    a, b = first.reset(), second.reset()
    for action in actions:
        a = first.step(a.set("action", action))["next"]
        b = second.step(b.set("action", action))["next"]
        assert torch.equal(a["observation"], b["observation"])
        assert "pixels" not in a
    check_env_specs(first)
    with pytest.raises(ValueError, match="frame_stack"):
        make_env(domain, pixels=False, frame_stack=2)
    first.close()
    second.close()


def test_episode_reward_is_the_return_so_far_and_restarts_with_the_episode():
    env = make_env("mountaincar", seed=0, size=16, pixels=False, episode_reward=True)
    check_env_specs(env)
    rollout = env.rollout(1200, break_when_any_done=False)
    reward, total = rollout["next", "reward"].squeeze(-1), rollout["next", "episode_reward"]
    done = rollout["next", "done"].squeeze(-1).nonzero().squeeze(-1)
    first = int(done[0]) + 1  # the first episode's steps
    assert torch.allclose(total[:first].squeeze(-1), reward[:first].cumsum(0), atol=1e-3)
    assert torch.allclose(total[first].squeeze(-1), reward[first], atol=1e-5)  # a new episode


# ----------------------------------------------- the GL backend the machine offers, forced
class FakeEGL:
    """OpenGL.EGL's calls that ``_restore_egl_context`` makes, on a fake current context."""

    EGL_NO_CONTEXT, EGL_DRAW, EGL_READ = "no context", "draw", "read"

    class EGLError(Exception):
        pass

    def __init__(self, context, refuse: bool = False) -> None:
        self.current, self.refuse, self.made_current = context, refuse, []

    def eglGetCurrentDisplay(self):
        return "display"

    def eglGetCurrentContext(self):
        return self.current

    def eglGetCurrentSurface(self, which):
        return f"{which} surface"

    def eglMakeCurrent(self, display, draw, read, context):
        self.made_current.append((display, draw, read, context))
        if self.refuse:  # the context belonged to an env closed since
            raise self.EGLError("EGL_BAD_CONTEXT")
        self.current = context


@pytest.fixture
def fake_egl(monkeypatch):
    import OpenGL

    monkeypatch.setenv("MUJOCO_GL", "egl")

    def install(context, refuse=False):
        egl = FakeEGL(context, refuse)
        monkeypatch.setattr(OpenGL, "EGL", egl, raising=False)  # `from OpenGL import EGL`
        return egl

    return install


def test_egl_the_context_current_before_a_render_is_current_after_it(fake_egl):
    from torchrl_pref.envs.domains import _restore_egl_context

    egl = fake_egl("dm_control's context")
    with _restore_egl_context():
        egl.current = "Meta-World's renderer"  # mujoco.Renderer makes its own current
    assert egl.current == "dm_control's context"
    assert egl.made_current == [("display", "draw surface", "read surface", egl.current)]
    with pytest.raises(RuntimeError, match="render failed"), _restore_egl_context():
        egl.current = "another"
        raise RuntimeError("render failed")
    assert egl.current == "dm_control's context"  # restored on the way out of an error too


def test_egl_nothing_is_restored_where_no_context_was_current(fake_egl):
    from torchrl_pref.envs.domains import _restore_egl_context

    egl = fake_egl(FakeEGL.EGL_NO_CONTEXT)
    with _restore_egl_context():
        egl.current = "Meta-World's renderer"
    assert egl.made_current == [] and egl.current == "Meta-World's renderer"


def test_egl_a_context_that_cannot_be_made_current_again_is_let_go(fake_egl):
    from torchrl_pref.envs.domains import _restore_egl_context

    egl = fake_egl("a closed env's context", refuse=True)
    with _restore_egl_context():
        pass
    assert len(egl.made_current) == 1  # tried once, the EGLError swallowed


@pytest.mark.parametrize("backend", ["osmesa", "glfw"])
def test_without_egl_the_context_guard_never_touches_egl(monkeypatch, backend):
    """MuJoCo on OSMesa (no GPU driver) or GLFW: PyOpenGL's EGL is not even imported."""
    import sys

    import OpenGL

    from torchrl_pref.envs.domains import _restore_egl_context

    monkeypatch.setenv("MUJOCO_GL", backend)
    monkeypatch.delattr(OpenGL, "EGL", raising=False)
    monkeypatch.setitem(sys.modules, "OpenGL.EGL", None)  # importing it raises ImportError
    ran = False
    with _restore_egl_context():
        ran = True
    assert ran


@pytest.mark.parametrize(
    "preset, expected",
    [({}, ("egl", "egl")), ({"MUJOCO_GL": "osmesa"}, ("osmesa", "osmesa")),
     ({"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "osmesa"}, ("egl", "osmesa"))],
)  # fmt: skip
def test_headless_defaults_follow_the_gl_backend_a_machine_sets(monkeypatch, preset, expected):
    """Unset: EGL for MuJoCo and PyOpenGL alike; a machine's own MUJOCO_GL (OSMesa where
    there is no GPU driver) is kept, and PyOpenGL follows it unless it is set too."""
    from torchrl_pref.envs.domains import _headless

    for name in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "SDL_VIDEODRIVER"):
        monkeypatch.delenv(name, raising=False)
    for name, value in preset.items():
        monkeypatch.setenv(name, value)
    _headless()
    import os

    assert (os.environ["MUJOCO_GL"], os.environ["PYOPENGL_PLATFORM"]) == expected
    assert os.environ["SDL_VIDEODRIVER"] == "dummy"


@pytest.mark.parametrize(
    "name, state",
    [("gym:Pendulum-v1", 3), ("dm_control:cartpole-swingup", 5), ("metaworld:reach-v3", 39)],
)
def test_an_env_named_by_its_family_gives_frames_and_its_state(name, state):
    from torchrl_pref.envs import episode_length

    env = make_env(name, seed=0, size=48)
    td = env.rollout(4)
    assert td["pixels"].shape == (4, 3, 48, 48) and td["pixels"].dtype == torch.uint8
    assert td["observation"].shape == (4, state) and td["pixels"].float().std() > 0
    check_env_specs(env)
    env.close()
    assert (
        episode_length(name)
        == {"gym": 200, "dm_control": 1000, "metaworld": 500}[name.split(":")[0]]
    )


@pytest.mark.parametrize(
    "name, match",
    [
        ("pong", "gym:<Gymnasium id>"),
        ("gym:", "expected one of"),
        ("dm_control:cartpole", "'<domain>-<task>'"),
        ("dm_control:cartpole-fly", "not a dm_control suite task"),
        ("gym:NoSuchEnv-v0", "gym:NoSuchEnv-v0"),
    ],
)
def test_a_bad_env_name_is_refused_naming_the_forms(name, match):
    from torchrl_pref.envs import episode_length

    with pytest.raises(ValueError, match=match):
        episode_length(name)
