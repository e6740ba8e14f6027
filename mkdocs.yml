site_name: torchrl_pref
site_description: TorchRL components for preference-based RL from pixels (PEBBLE + motion-mask augmentation)
repo_url: https://github.com/torchrl-pref/torchrl_pref
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
nav:
  - Home: index.md
  - Getting started: getting_started.md
  - User guide:
      - MotionMaskAugment: augmentation.md
      - Reward learning: reward_learning.md
      - Environments: envs.md
      - The PEBBLE recipe: recipe.md
      - Labelling in the browser: human_labelling.md
      - Scaling out: scaling.md
      - Hardware branches and their tests: hardware_branches.md
  - File formats: formats.md
  - Results: results.md
  - API reference:
      - Transforms: api/transforms.md
      - Modules: api/modules.md
      - Objectives: api/objectives.md
      - Data: api/data.md
      - Teachers: api/teachers.md
      - The preference round: api/feedback.md
      - Environments: api/envs.md
      - Recording: api/record.md
      - Labelling: api/labelling.md
      - Study tooling: api/studies.md
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            members_order: source
            merge_init_into_class: true
            show_if_no_docstring: false
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:       # docs/results.md includes the tables `make curves` writes
      base_path: [docs]
      check_paths: true
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: ignore
    unrecognized_links: warn
