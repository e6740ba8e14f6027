"""The package's layout (issue 24): what lives at the root, and imports that only go down."""

from __future__ import annotations

import ast
from graphlib import CycleError, TopologicalSorter
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "torchrl_pref"


def imports_of(path: Path) -> set[str]:
    """The ``torchrl_pref`` modules ``path`` imports, at any depth of the file."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {name for name in found if name.split(".")[0] == "torchrl_pref"}


def part(module: str) -> str:
    """``torchrl_pref.feedback.round`` -> ``feedback``; root modules keep their name."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "torchrl_pref"


def test_the_root_holds_only_the_face_the_extras_and_the_run_checkpoints():
    loose = sorted(p.name for p in PACKAGE.glob("*.py"))
    assert loose == ["__init__.py", "_extras.py", "checkpoints.py"]


def test_the_folders_import_each_other_without_a_cycle():
    graph: dict[str, set[str]] = {}
    for path in PACKAGE.rglob("*.py"):
        module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if path.parent == PACKAGE and path.name == "__init__.py":
            continue  # the face imports everything it exports
        source = part(module.removesuffix(".__init__"))
        targets = {part(m) for m in imports_of(path)} - {source, "torchrl_pref"}
        graph.setdefault(source, set()).update(targets)
    try:
        order = list(TopologicalSorter(graph).static_order())
    except CycleError as err:
        raise AssertionError(f"the folders import in a cycle: {err.args[1]}") from err
    # the method's parts never reach the study tooling; the round comes after its parts
    assert not any("studies" in deps for name, deps in graph.items() if name != "studies")
    assert order.index("data") < order.index("feedback") and order.index("modules") < order.index(
        "feedback"
    )


def test_no_module_imports_one_that_imports_it_back():
    """Module by module, not only folder by folder (``modules/reward.py`` and
    ``modules/reward_file.py`` imported each other, the second lazily, inside functions).
    The packages' ``__init__`` faces are left out: they import what they export."""
    modules = {
        ".".join(p.relative_to(REPO).with_suffix("").parts): p
        for p in PACKAGE.rglob("*.py")
        if p.name != "__init__.py"
    }
    graph = {name: imports_of(path) & modules.keys() for name, path in modules.items()}
    try:
        list(TopologicalSorter(graph).static_order())
    except CycleError as err:
        raise AssertionError(f"modules import in a cycle: {err.args[1]}") from err


def test_the_face_exports_no_study_tooling():
    import torchrl_pref

    tree = ast.parse((PACKAGE / "__init__.py").read_text())
    loaded = {n.module for n in tree.body if isinstance(n, ast.ImportFrom) and n.module}
    assert not any(m.startswith("torchrl_pref.studies") for m in loaded), loaded
    assert "EpisodeCache" not in torchrl_pref.__all__


def test_the_wheel_lists_every_subpackage_and_the_recipes():
    """pyproject.toml names the packages (recipes/ goes in as ``torchrl_pref_recipes``):
    a new subpackage missing from the list would be missing from the wheel."""
    import tomllib

    config = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    tree = {
        ".".join(p.parent.relative_to(REPO).parts)
        for p in (REPO / "torchrl_pref").rglob("__init__.py")
    }
    assert set(config["packages"]) == tree | {"torchrl_pref_recipes"}
    assert config["package-dir"] == {"torchrl_pref_recipes": "recipes"}
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["torchrl-pref-pebble"] == "torchrl_pref_recipes.pebble_aug:main"


def test_the_face_follows_pebble_s_phases_and_moved_names_still_import():
    """The seed phase, the unsupervised reward, the critic reset and the SAC step are on
    the face; the selectors' internals left it for ``torchrl_pref.feedback`` and study
    tooling for ``torchrl_pref.studies``, each still importable from the face with a
    DeprecationWarning naming its home."""
    import warnings

    import pytest

    import torchrl_pref
    from torchrl_pref import feedback, studies

    for name in (
        "SeedStepsThenPolicy",
        "HeldRandomPolicy",
        "StateEntropyReward",
        "reset_critic",
        "sac_update",
    ):
        assert name in torchrl_pref.__all__ and getattr(torchrl_pref, name)
    for name, home in (
        ("member_preference_probs", feedback),
        ("pair_features", feedback),
        ("EpisodeCache", studies),
    ):
        assert name not in torchrl_pref.__all__
        with pytest.warns(DeprecationWarning, match=f"moved to {home.__name__}.{name}"):
            assert getattr(torchrl_pref, name) is getattr(home, name)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(AttributeError, match="no attribute 'nothing'"):
            torchrl_pref.nothing  # noqa: B018


TESTS = REPO / "tests"

#: Modules whose tests live in another module's test file (the module -> that file).
TESTED_ELSEWHERE = {
    "data/errors.py": "tests/data/test_ring_checkpoint.py (the errors it raises)",
    "data/integrity.py": "tests/e2e/test_hostile_run_dir.py (every file of a run damaged)",
    "labelling/clips.py": "tests/labelling/test_server.py (the clips a page serves)",
    "labelling/db.py": "tests/labelling/test_server.py, tests/e2e/test_hostile_run_dir.py",
    "studies/textures.py": "tests/envs/test_scenery.py",
    "teachers/base.py": "tests/teachers/test_simulated.py, tests/teachers/test_human.py",
    "transforms/_motion_numba.py": "tests/transforms/test_motion_kernels.py (its kernel)",
    "transforms/perturbations.py": "tests/transforms/test_motion_mask.py",
    "transforms/state_entropy.py": "tests/modules/test_exploration.py (the kNN reward)",
}


def test_every_module_has_its_test_file_or_says_where_it_is_tested():
    """``torchrl_pref/<sub>/<module>.py`` -> ``tests/<sub>/test_<module>.py`` (a leading
    underscore dropped), or a line of ``TESTED_ELSEWHERE`` naming a file that exists."""
    missing, stale = [], []
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE)
        if path.name in ("__init__.py", "__main__.py"):
            continue
        mirror = TESTS / rel.parent / f"test_{path.stem.lstrip('_')}.py"
        if mirror.exists():
            if rel.as_posix() in TESTED_ELSEWHERE:
                stale.append(rel.as_posix())
            continue
        where = TESTED_ELSEWHERE.get(rel.as_posix())
        if where is None or not (REPO / where.split(" ")[0].rstrip(",")).exists():
            missing.append(f"{rel} (expected {mirror.relative_to(REPO)})")
    assert not missing, f"modules without a test file: {missing}"
    assert not stale, f"listed in TESTED_ELSEWHERE but tested in their own file: {stale}"


def test_the_tests_mirror_the_package_s_folders():
    """A test folder is a subpackage's, or one of the folders for what is not a module:
    the recipes, the scripts, and end-to-end runs."""
    subpackages = {p.parent.name for p in PACKAGE.glob("*/__init__.py")}
    folders = {p.name for p in TESTS.iterdir() if p.is_dir() and p.name != "__pycache__"}
    assert folders <= subpackages | {"recipes", "scripts", "e2e"}, folders - subpackages
    assert not sorted(p.name for p in TESTS.glob("test_*.py") if p.stem not in ROOT_TESTS)


#: Tests at the root: the root modules' (``checkpoints``, ``_extras``) and the project's.
ROOT_TESTS = {"test_checkpoints", "test_extras", "test_layout", "test_docs"}
