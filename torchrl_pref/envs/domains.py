"""Environment factories for the paper's three domains, on rendered pixels.

Every factory returns a TorchRL env with:

* ``pixels``: uint8 ``[C, size, size]`` frames (RGB or grayscale, optionally
  stacked along channels), what the reward model sees;
* ``observation``: the float32 low-dimensional state, what a state policy sees;
* ``reward``: the environment's true reward, float32 (kept for the teacher and
  the evaluation; the learned reward is written elsewhere by the recipe);
* ``terminated`` apart from ``truncated``: episodes of these domains end by time
  limit, and ``SACLoss`` bootstraps through truncation only if told apart;
* for sweep-into, ``success`` from Meta-World's info.

``fast_render`` (default on) turns MuJoCo's shadows and anti-aliasing off
before the first render (later it has no effect), and draws MountainCar's scene
with OpenCV at the frame size (``torchrl_pref.envs.mountaincar_render``) instead of
gymnasium's 400x600 pygame render; it applies to training and evaluation alike,
so the reward model sees one style. Measured with random actions on a 2-core CPU
(Mesa EGL), whole env steps including the frame: quadruped-walk 22 -> 91 steps/s,
sweep-into 11 -> 55 steps/s, MountainCar at 48x48 grey 333 -> 1496 steps/s
(``benchmarks/render.py``, one thread).
"""

from __future__ import annotations

import atexit
import contextlib
import os
import weakref
from typing import Any, Literal

import numpy as np
import torch
from torchrl.data import Unbounded
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvBase,
    InitTracker,
    RewardSum,
    StepCounter,
    TransformedEnv,
)

from torchrl_pref._extras import require
from torchrl_pref.transforms.frames import PrepareFrames

Domain = Literal["mountaincar", "quadruped_walk", "sweep_into"]
DOMAINS = ("mountaincar", "quadruped_walk", "sweep_into")

#: Episode lengths (steps) of each domain's time limit.
EPISODE_LENGTHS = {"mountaincar": 999, "quadruped_walk": 1000, "sweep_into": 500}
#: Domains whose episodes terminate only at the goal (MountainCar's flag): there, a
#: terminated episode is a success.
TERMINATES_AT_GOAL = ("mountaincar",)


#: Prefixes of an env named by its family (``make_env("gym:Pendulum-v1")``).
FAMILIES = ("gym", "dm_control", "metaworld")


def split_name(name: str) -> tuple[str, str]:
    """``"gym:Pendulum-v1"`` -> ``("gym", "Pendulum-v1")``; a preset -> ``("preset", name)``.

    Examples:
        >>> split_name("dm_control:cartpole-swingup"), split_name("sweep_into")
        (('dm_control', 'cartpole-swingup'), ('preset', 'sweep_into'))
    """
    if name in DOMAINS:
        return "preset", name
    family, _, rest = name.partition(":")
    if family not in FAMILIES or not rest:
        raise ValueError(
            f"Unknown domain {name!r}; expected one of {DOMAINS}, or an env by name: "
            "'gym:<Gymnasium id>', 'dm_control:<domain>-<task>' or 'metaworld:<task>' "
            "(e.g. 'gym:Pendulum-v1', 'dm_control:cartpole-swingup', 'metaworld:reach-v3')."
        )
    if family == "dm_control" and "-" not in rest:
        raise ValueError(f"{name!r}: a dm_control env is named '<domain>-<task>'.")
    return family, rest


def _named_episode_length(family: str, name: str) -> int:
    """The time limit of an env named by its family, read without stepping it."""
    if family == "gym":
        require("envs", "gymnasium")
        import gymnasium as gym

        try:
            steps = gym.spec(name).max_episode_steps
        except gym.error.Error as err:
            raise ValueError(f"gym:{name}: {err}") from err
        if steps is None:
            raise ValueError(f"gym:{name} has no time limit: set env.max_steps.")
        return int(steps)
    if family == "metaworld":
        return 500  # every Meta-World v3 task's max_path_length
    require("envs", "dm_control")
    from dm_control import suite

    domain, task = name.split("-", 1)
    if (domain, task) not in suite.ALL_TASKS:
        raise ValueError(f"dm_control:{name} is not a dm_control suite task.")
    env = suite.load(domain, task)
    try:
        return int(env._step_limit)
    finally:
        env.close()


def episode_length(domain: Domain | str, max_steps: int | None = None) -> int:
    """Steps of a full episode of ``domain``: its time limit, or ``max_steps`` if sooner
    (``make_env(max_steps=)``).

    Examples:
        >>> episode_length("mountaincar"), episode_length("mountaincar", max_steps=100)
        (999, 100)
        >>> episode_length("sweep_into", max_steps=2000)
        500
    """
    family, name = split_name(domain)
    limit = EPISODE_LENGTHS[name] if family == "preset" else _named_episode_length(family, name)
    return limit if max_steps is None else min(limit, max_steps)


def _headless() -> None:
    # MuJoCo picks its GL backend when first imported: set it before that happens.
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])


_headless()


def _fast_render(model) -> None:
    model.vis.quality.shadowsize = 0
    model.vis.quality.offsamples = 0


def seed_everything(seed: int) -> None:
    """Seed torch and numpy: random-policy actions come from torch's global RNG."""
    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002  (gymnasium and dm_control draw from it)


def _mountaincar(seed: int, size: int, fast_render: bool, pixels: bool = True) -> EnvBase:
    from torchrl.envs import GymEnv, GymWrapper

    if fast_render and pixels:
        import gymnasium as gym

        from torchrl_pref.envs.mountaincar_render import DrawnMountainCar

        raw = gym.make("MountainCarContinuous-v0", render_mode="rgb_array")
        env = GymWrapper(DrawnMountainCar(raw, size), from_pixels=True, pixels_only=False)
    else:
        env = GymEnv("MountainCarContinuous-v0", from_pixels=pixels, pixels_only=False)
    env.set_seed(seed)
    return env


def _no_reflections(scene) -> None:
    import mujoco

    scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = 0


def _close_renderer_of(wrapper: weakref.ref) -> None:
    pixels = wrapper()
    if pixels is not None:
        pixels.close_renderer()


def _dm_control_pixels(env, size: int, camera: int, reflections: bool):
    """dm_control's pixel wrapper, drawing with one ``mujoco.Renderer`` kept for the env.

    ``physics.render`` builds a new camera and scene at every call (quadruped-walk at
    64x64: 7.2 ms a frame against 4.4 ms here, the same pixels); ``reflections=False``
    also skips the floor's mirrored second pass (2.0 ms). The previously current EGL
    context is restored after each frame, as for Meta-World.
    """
    import mujoco
    from dm_control.suite.wrappers import pixels

    class RendererPixels(pixels.Wrapper):
        renderer = None

        def _render(self) -> np.ndarray:
            physics = self._env.physics
            with _restore_egl_context():
                if self.renderer is None:
                    self.renderer = mujoco.Renderer(physics.model.ptr, height=size, width=size)
                    if not reflections:
                        _no_reflections(self.renderer.scene)
                    # an env left open is closed at exit while EGL is still loaded (atexit
                    # runs last-registered first: after this, before EGL's own teardown)
                    atexit.register(_close_renderer_of, weakref.ref(self))
                self.renderer.update_scene(physics.data.ptr, camera=camera)
                return self.renderer.render()

        def _add_pixel_observation(self, time_step):
            observation = type(time_step.observation)(time_step.observation)
            observation[self._observation_key] = self._render()
            return time_step._replace(observation=observation)

        def close_renderer(self) -> None:
            if self.renderer is not None:
                with _restore_egl_context():
                    self.renderer.close()
                self.renderer = None

    return RendererPixels(
        env, pixels_only=False, render_kwargs={"height": size, "width": size, "camera_id": camera}
    )


def _dm_control(
    domain: str,
    task: str,
    camera: int,
    seed: int,
    size: int,
    fast_render: bool,
    pixels: bool = True,
    reflections: bool = True,
) -> EnvBase:
    from dm_control import suite
    from torchrl.envs import DMControlWrapper

    base = suite.load(domain, task, task_kwargs={"random": seed})
    if fast_render:
        _fast_render(base.physics.model)

    class FreeingDMControlWrapper(DMControlWrapper):
        """Frees the GL contexts on close, while EGL is still up (left to ``__del__``
        at exit, dm_control prints tracebacks after everything else)."""

        def close(self, *, raise_if_closed: bool = True) -> None:
            super().close(raise_if_closed=raise_if_closed)
            if hasattr(self._env, "close_renderer"):
                self._env.close_renderer()  # made again on the next frame
            physics = getattr(self._env, "physics", None)
            if physics is None:
                raise RuntimeError(f"{type(self._env).__name__} has no physics to free.")
            # Only the GL contexts: the physics stays usable (a closed TorchRL env may be
            # stepped again) and makes new contexts on its next render.
            with physics._contexts_lock:
                if physics._contexts:
                    physics._free_rendering_contexts()

    env = _dm_control_pixels(base, size, camera, reflections) if pixels else base
    wrapped = FreeingDMControlWrapper(env, from_pixels=False, pixels_only=False)
    wrapped.from_pixels = pixels
    return wrapped


def _quadruped_walk(
    seed: int, size: int, fast_render: bool, pixels: bool = True, reflections: bool = True
) -> EnvBase:
    # camera 2: the tracking view; 0 is far away, 1 too close
    return _dm_control("quadruped", "walk", 2, seed, size, fast_render, pixels, reflections)


@contextlib.contextmanager
def _restore_egl_context():
    """Puts back whichever EGL context was current (no-op unless MUJOCO_GL=egl)."""
    if os.environ.get("MUJOCO_GL") != "egl":
        yield
        return
    from OpenGL import EGL

    display = EGL.eglGetCurrentDisplay()
    context = EGL.eglGetCurrentContext()
    draw = EGL.eglGetCurrentSurface(EGL.EGL_DRAW)
    read = EGL.eglGetCurrentSurface(EGL.EGL_READ)
    try:
        yield
    finally:
        if context != EGL.EGL_NO_CONTEXT:
            # The previous context may belong to an env closed since: nothing to restore.
            with contextlib.suppress(EGL.EGLError):
                EGL.eglMakeCurrent(display, draw, read, context)


def _metaworld_fixes(
    env, size: int, camera: str = "corner", info_keys=("success",), reflections: bool = True
):
    """Gymnasium wrapper for what TorchRL cannot take from Meta-World as it is.

    * its ``info`` holds Python floats, which TorchRL's info reader cannot read;
    * gymnasium's MuJoCo renderer makes its EGL context current once, at creation,
      so a dm_control env (or another Meta-World env) rendering in the same
      thread leaves it drawing black frames. Frames are rendered with
      ``mujoco.Renderer``, which makes its context current at every render, and
      the previously current context is restored (dm_control caches it).
    """
    import gymnasium as gym
    import mujoco

    class MetaWorldFixes(gym.Wrapper):
        renderer = None
        segmentation_renderer = None

        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            info = {k: np.asarray([info.get(k, 0.0)], dtype=np.float32) for k in info_keys}
            return obs, reward, terminated, truncated, info

        def reset(self, **kwargs):
            if kwargs.get("seed") is not None:
                # MT1's task wrapper draws the episode's task before it passes the seed
                # on: seeded first, a seeded reset starts from the same task every time
                self.env.unwrapped.np_random = np.random.default_rng(kwargs["seed"])
            obs, _ = self.env.reset(**kwargs)
            return obs, {k: np.zeros(1, np.float32) for k in info_keys}

        def render(self):
            base = self.env.unwrapped
            with _restore_egl_context():
                if self.renderer is None:
                    self.renderer = mujoco.Renderer(base.model, height=size, width=size)
                    if not reflections:
                        _no_reflections(self.renderer.scene)
                self.renderer.update_scene(base.data, camera=camera)
                return self.renderer.render()

        def segmentation(self) -> np.ndarray:
            """The scenery pixels of the current frame (``torchrl_pref.envs.scenery``)."""
            from torchrl_pref.envs.scenery import scenery_mask, static_geoms

            base: Any = self.env.unwrapped  # a MuJoCo env: gym.Env declares no model, data
            with _restore_egl_context():
                if self.segmentation_renderer is None:
                    renderer = mujoco.Renderer(base.model, height=size, width=size)
                    renderer.enable_segmentation_rendering()
                    self.segmentation_renderer = renderer
                self.segmentation_renderer.update_scene(base.data, camera=camera)
                segmentation = self.segmentation_renderer.render()
            return scenery_mask(segmentation, static_geoms(base.model))

        def close(self):
            with _restore_egl_context():
                for renderer in (self.renderer, self.segmentation_renderer):
                    if renderer is not None:
                        renderer.close()
            self.renderer = self.segmentation_renderer = None
            super().close()

    return MetaWorldFixes(env)


def _sweep_into(
    seed: int,
    size: int,
    fast_render: bool,
    pixels: bool = True,
    reflections: bool = True,
    task: str = "sweep-into-v3",
) -> EnvBase:
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/MT1)
    from torchrl.envs import GymWrapper
    from torchrl.envs.libs.gym import default_info_dict_reader

    raw = gym.make(
        "Meta-World/MT1",
        env_name=task,
        seed=seed,
        render_mode="rgb_array",
        camera_name="corner",
        width=size,
        height=size,
    )
    if fast_render:
        # a MuJoCo env: gym.Env declares no model
        _fast_render(raw.unwrapped.model)  # type: ignore[attr-defined]
    wrapped = _metaworld_fixes(raw, size, reflections=reflections)
    # Its declared bounds have low == high on 3 dims and are left by real states.
    wrapped.observation_space = gym.spaces.Box(
        -np.inf, np.inf, raw.observation_space.shape, np.float64
    )
    env = GymWrapper(wrapped, from_pixels=pixels, pixels_only=False)
    reader = default_info_dict_reader(
        ["success"], spec={"success": Unbounded((1,), dtype=torch.float32)}
    )
    env.set_info_dict_reader(reader)
    env.set_seed(seed)
    return env


def _named_gym(name: str, seed: int, pixels: bool) -> EnvBase:
    from torchrl.envs import GymEnv

    env = GymEnv(name, from_pixels=pixels, pixels_only=False)
    env.set_seed(seed)
    return env


def _named_dm_control(
    name: str, seed: int, size: int, fast_render: bool, pixels: bool, reflections: bool
) -> EnvBase:
    domain, task = name.split("-", 1)
    return _dm_control(domain, task, 0, seed, size, fast_render, pixels, reflections)


def _named_metaworld(
    name: str, seed: int, size: int, fast_render: bool, pixels: bool, reflections: bool
) -> EnvBase:
    return _sweep_into(seed, size, fast_render, pixels, reflections, task=name)


def make_env(
    domain: Domain | str = "mountaincar",
    seed: int = 0,
    size: int = 84,
    grayscale: bool = False,
    frame_stack: int = 1,
    fast_render: bool = True,
    reflections: bool = True,
    device: str | torch.device = "cpu",
    pixels: bool = True,
    episode_reward: bool = False,
    max_steps: int | None = None,
) -> TransformedEnv:
    """One of the paper's domains, or any env by name, on pixels with the state, as a
    TorchRL env.

    Args:
        domain: ``"mountaincar"`` (gymnasium MountainCarContinuous-v0, pygame renders
            400x600), ``"quadruped_walk"`` (dm_control, camera 2) or
            ``"sweep_into"`` (Meta-World sweep-into-v3, corner camera); or an env by
            name: ``"gym:<id>"`` (a Gymnasium id with a Box observation; its
            ``render()`` frames), ``"dm_control:<domain>-<task>"`` (camera 0, the state
            entries concatenated) or ``"metaworld:<task>"`` (an MT1 task, corner camera).
        seed: seeds torch, numpy and the env.
        size: frame height and width.
        grayscale: one channel instead of RGB.
        frame_stack: frames stacked along channels (``C = frame_stack * channels``).
        fast_render: MuJoCo shadows and anti-aliasing off (the two MuJoCo domains);
            MountainCar drawn at ``size`` by OpenCV rather than by pygame at 400x600.
        reflections: False skips the mirrored second pass of MuJoCo's reflective
            floor and table (quadruped-walk 4.4 -> 2.0 ms a 64x64 frame, sweep-into
            9.6 -> 5.5 ms; pixels differ by 0.75 and 0.02 grey levels on average); no
            effect on MountainCar.
        device: device of the output tensordicts.
        pixels: False renders nothing (``observation`` only): an evaluation env of
            a state policy, whose frames nobody reads.
        episode_reward: append TorchRL's ``RewardSum``: each episode's return so far
            as ``episode_reward`` (a reset that no ``done`` preceded starts it anew).
        max_steps: episodes end (truncated) after this many steps, if sooner than
            the domain's own limit (``EPISODE_LENGTHS``); None keeps that limit.

    Examples:
        >>> env = make_env("mountaincar", seed=0)
        >>> td = env.reset()
        >>> td["pixels"].shape, td["pixels"].dtype, td["observation"].shape
        (torch.Size([3, 84, 84]), torch.uint8, torch.Size([2]))
    """
    family, name = split_name(domain)  # an unknown name is refused here, naming the forms
    presets = {
        "mountaincar": "gymnasium",
        "quadruped_walk": "dm_control",
        "sweep_into": "metaworld",
    }
    require(
        "envs", presets[name] if family == "preset" else {"gym": "gymnasium"}.get(family, family)
    )
    if frame_stack < 1:
        raise ValueError(f"frame_stack must be >= 1, got {frame_stack}.")
    if max_steps is not None and (isinstance(max_steps, bool) or max_steps < 1):
        raise ValueError(f"max_steps must be None or an integer >= 1, got {max_steps!r}.")
    seed_everything(seed)
    transforms = []
    if domain == "mountaincar":
        base = _mountaincar(seed, size, fast_render, pixels)
    elif domain == "quadruped_walk":
        base = _quadruped_walk(seed, size, fast_render, pixels, reflections)
    elif domain == "sweep_into":
        base = _sweep_into(seed, size, fast_render, pixels, reflections)
    elif family == "gym":
        base = _named_gym(name, seed, pixels)
    elif family == "dm_control":
        base = _named_dm_control(name, seed, size, fast_render, pixels, reflections)
    else:
        base = _named_metaworld(name, seed, size, fast_render, pixels, reflections)
    if domain == "quadruped_walk" or family == "dm_control":  # named entries: one state vector
        state_keys = [k for k in base.observation_spec if k != "pixels"]
        transforms.append(CatTensors(in_keys=state_keys, out_key="observation"))
    if pixels:
        metaworld = domain == "sweep_into" or family == "metaworld"
        transforms.append(PrepareFrames(size=size, grayscale=grayscale, flip=metaworld))
    elif frame_stack > 1:
        raise ValueError("frame_stack stacks frames: it needs pixels=True.")
    transforms += [
        DoubleToFloat(),
        InitTracker(),
        StepCounter(max_steps),  # None: the wrapped envs enforce their own time limits
    ]
    if frame_stack > 1:
        transforms.append(CatFrames(N=frame_stack, dim=-3, in_keys=["pixels"]))
    env = TransformedEnv(base, Compose(*transforms), device=device)
    if episode_reward:
        env.append_transform(RewardSum())
    return env
