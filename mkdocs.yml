site_name: gtpslam-env
site_description: A benchmark for multi-agent SLAM with game-theoretic priors (GTP-SLAM) on highway-env
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - content.code.copy
    - search.suggest

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

hooks:
  - scripts/mkdocs_hooks.py

plugins:
  - search
  - gen-files:
      scripts:
        - scripts/gen_ref_pages.py
  - literate-nav:
      nav_file: SUMMARY.md
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: null
            extensions:
              - scripts/griffe_docstrings.py:DocstringsAsWritten
            show_source: false
            show_root_heading: false
            show_submodules: false
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
            show_signature_annotations: true
            separate_signature: true

validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Environments:
      - environments/index.md
      - Observation, reward and episode end: environments/highway.md
      - Scenarios: environments/scenarios.md
      - The world and what an estimator is told: environments/world.md
      - Episode logs: environments/logs.md
      - Reinforcement learning: environments/rl.md
      - RL tasks and the planner: tasks.md
  - Estimators:
      - estimators/index.md
      - Writing a plugin: estimators/plugins.md
      - Online estimation: estimators/online.md
      - How gtp-slam-online works: estimators/gtp-slam-online.md
      - Uncertainty and evo: estimators/uncertainty.md
      - The plan-deviation model: estimators/plan-deviation.md
  - Benchmark:
      - benchmark/index.md
      - Results: benchmark/results.md
  - Datasets and leaderboard: datasets.md
  - Speed: speed.md
  - Glossary: glossary.md
  - Developing: developing.md
  - API reference: reference/
