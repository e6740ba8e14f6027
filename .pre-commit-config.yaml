# `pip install pre-commit && pre-commit install`: before each commit, the lint `make lint`
# runs (ruff's checks and its format check, mypy on the package, pyproject.toml's rules) and the YAML parses.
repos:
  - repo: https://github.com/astral-sh/ruff-pre-commit
    rev: v0.17.8  # the ruff of the dev extra here
    hooks:
      - id: ruff-check
      - id: ruff-format
        args: [--check]
  - repo: https://github.com/pre-commit/pre-commit-hooks
    rev: v5.0.0
    hooks:
      - id: check-yaml
  - repo: local
    hooks:
      - id: mypy
        name: mypy (torchrl_pref, pyproject.toml's [tool.mypy])
        entry: mypy
        language: system  # the dev extra's mypy, with the package's dependencies installed
        pass_filenames: false
        types: [python]
