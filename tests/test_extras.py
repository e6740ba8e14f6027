"""The core install: `import torchrl_pref` loads no simulator, web server, wandb or Hydra."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchrl_pref._extras import require

#: What the extras bring; none of it may load with the core package. (mujoco is left out:
#: torchrl.envs itself imports it whenever it is installed.)
EXTRA_MODULES = (
    "starlette",
    "uvicorn",
    "wandb",
    "hydra",
    "gymnasium",
    "pygame",
    "dm_control",
    "metaworld",
    "matplotlib",
    "imageio_ffmpeg",
)


def test_core_import_loads_no_extra():
    code = (
        f"import sys, torchrl_pref\nprint(sorted(m for m in {EXTRA_MODULES!r} if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines()[-1] == "[]"


def test_a_missing_extra_is_named():
    with pytest.raises(ImportError, match=r"torchrl-pref\[human\]"):
        require("human", "no_such_module_for_torchrl_pref")
