#!/usr/bin/env bash
# The core install alone: build the sdist and the wheel, install the wheel with its core
# dependencies only into a fresh venv, import the package and run README's short example.
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON="${PYTHON:-python3}"
TORCH_SPEC="${TORCH_SPEC:-torch==2.13.0}"
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
.venv/bin/python -m build --sdist --wheel --outdir "$work/dist" . >/dev/null
# the project's own venv builds it too, without isolation (setuptools alone, no "wheel")
.venv/bin/python -m build --no-isolation --sdist --wheel --outdir "$work/dist_no_isolation" . >/dev/null
rm -rf build torchrl_pref.egg-info
# what the package index shows and accepts: the long description renders, the metadata holds
.venv/bin/twine check --strict "$work"/dist/* "$work"/dist_no_isolation/*
# the sdist holds the package, the recipes and what builds them, not tests that cannot run
# without the repository
# (the listing is read whole first: `grep -q` on tar's pipe ends tar with SIGPIPE, which
# pipefail reports as a failure)
listing="$(tar tzf "$work"/dist/*.tar.gz)"
if grep -E "/tests/|/conftest.py$" <<<"$listing"; then
  echo "the sdist ships tests it cannot run" >&2
  exit 1
fi
grep -q "/recipes/config/pebble_aug.yaml$" <<<"$listing" \
  || { echo "the sdist lacks the recipes' configs" >&2; exit 1; }
"$PYTHON" -m venv "$work/venv"
"$work/venv/bin/python" -m pip install --quiet --upgrade pip
"$work/venv/bin/python" -m pip install --quiet "$TORCH_SPEC"
"$work/venv/bin/python" -m pip install --quiet "$work"/dist/*.whl
# the README's first python block (the short example) runs on the core install
"$work/venv/bin/python" - README.md <<'PY'
import re, sys
text = open(sys.argv[1]).read()
example = re.search(r"## A short example\n.*?```python\n(.*?)```", text, re.S).group(1)
exec(compile(example, "README example", "exec"))
import torchrl_pref
missing = [m for m in ("starlette", "wandb", "hydra", "gymnasium", "dm_control") if m in sys.modules]
assert not missing, f"the core import loaded {missing}"
try:
    torchrl_pref.HumanTeacher
except ImportError as err:
    assert "torchrl-pref[human]" in str(err), err
else:
    raise AssertionError("HumanTeacher imported without the human extra")
from importlib import metadata
assert torchrl_pref.__version__ == metadata.version("torchrl-pref"), torchrl_pref.__version__
print("core install: README example ran;", torchrl_pref.__version__)
PY
# what a user gets in the wheel: the licence, the typing marker, one version
wheel="$(ls "$work"/dist/*.whl)"
"$work/venv/bin/python" - "$wheel" <<'PY'
import re, sys, zipfile
names = zipfile.ZipFile(sys.argv[1]).namelist()
assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names), "LICENSE not in the wheel"
assert "torchrl_pref/py.typed" in names, "py.typed not in the wheel"
for recipe in ("torchrl_pref_recipes/pebble_aug.py", "torchrl_pref_recipes/config/pebble_aug.yaml",
               "torchrl_pref_recipes/config/teacher/simulated.yaml"):
    assert recipe in names, f"{recipe} not in the wheel"
points = next(n for n in names if n.endswith("entry_points.txt"))
assert "torchrl-pref-pebble = torchrl_pref_recipes.pebble_aug:main" in zipfile.ZipFile(sys.argv[1]).read(points).decode()
init = zipfile.ZipFile(sys.argv[1]).read("torchrl_pref/__init__.py").decode()
assert not re.search(r"__version__\s*=\s*['\"]", init), "a second version string in __init__"
print("wheel: LICENSE, py.typed, one version source")
PY
ls "$work/dist"
