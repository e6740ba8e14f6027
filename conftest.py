"""Temporary files of every test and doctest go to its pytest ``tmp_path``.

So does the per-machine cache of ``precision="auto"``'s choices
(``TORCHRL_PREF_CACHE_DIR``, inherited by the recipes' subprocesses): a test decides
afresh, and the suite never writes to the user's home.

pytest removes the ``tmp_path`` of passed tests (``tmp_path_retention_policy``
in pyproject.toml), so ``tempfile.mkdtemp()`` in a docstring's example leaves
nothing behind in the system's temporary directory.
"""

from __future__ import annotations

import tempfile

import pytest


@pytest.fixture(autouse=True)
def _temporary_files_in_tmp_path(tmp_path, monkeypatch):
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    monkeypatch.setenv("TORCHRL_PREF_CACHE_DIR", str(tmp_path / "cache"))
