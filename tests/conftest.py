"""Shared pytest fixtures and headless-rendering settings."""

from __future__ import annotations

import functools
import os

# Headless rendering for pygame (MountainCar) and MuJoCo (dm_control, Meta-World);
# set before any of them is imported.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("WANDB_MODE", "offline")

import pytest
from torchrl.envs import ParallelEnv


@pytest.fixture
def maybe_fork_ParallelEnv():
    """ParallelEnv with fork start method: workers inherit the test module's classes."""
    return functools.partial(ParallelEnv, mp_start_method="fork")


@pytest.fixture(autouse=True)
def _seed_global_rngs():
    """Random-policy actions come from torch's global RNG: seed it for every test."""
    import numpy as np
    import torch

    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002  (third-party code draws from the legacy global RNG)


def pytest_unconfigure(config):
    """Free the MuJoCo renderers of closed envs while EGL is still up.

    dm_control frees a renderer's GL context in ``__del__``; left to the interpreter's
    exit, that runs after EGL's own clean-up and prints tracebacks after pytest's summary.
    """
    import gc

    gc.collect()


@pytest.fixture(params=["native_bf16", "no_native_bf16"])
def bf16_branch(request, monkeypatch):
    """Each of ``precision="auto"``'s hardware branches, whatever this machine has.

    Forced through ``TORCHRL_PREF_NATIVE_BF16`` (what ``native_bf16`` reads first), so
    subprocesses take the same branch, and by patching ``native_bf16`` itself; bf16 runs
    emulated (slow, correct) where the CPU lacks it. The per-process choices are cleared
    so each test decides afresh.
    """
    from torchrl_pref.modules import precision

    native = request.param == "native_bf16"
    monkeypatch.setenv("TORCHRL_PREF_NATIVE_BF16", "1" if native else "0")
    monkeypatch.setattr(precision, "native_bf16", lambda device: native)
    monkeypatch.setattr(precision, "_CHOICES", {})
    return request.param
