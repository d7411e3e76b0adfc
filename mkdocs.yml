site_name: jaxdqn
site_description: Value-based deep RL in JAX, many seeds vmapped in one process.
docs_dir: docs
# The site mirrors the repository: docs/ at its root, benchmarks/*.md and its plots under
# benchmarks/ (docs/hooks.py adds them), so a link that works in the repository works here.
exclude_docs: |
  hooks.py
hooks:
  - docs/hooks.py
theme:
  name: material
  features:
    - navigation.sections
    - navigation.indexes
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo
      accent: indigo
extra_css:
  - stylesheets/extra.css
markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.details
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            heading_level: 2
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            filters: ["!^_"]
            merge_init_into_class: true
            show_symbol_type_heading: true
            show_symbol_type_toc: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - Methods:
      - methods/index.md
      - DQN: methods/dqn.md
      - Double DQN: methods/double.md
      - Dueling networks: methods/dueling.md
      - n-step returns: methods/n-step.md
      - Prioritized replay: methods/prioritized.md
      - C51 (distributional): methods/c51.md
      - Noisy nets: methods/noisy.md
      - Rainbow: methods/rainbow.md
      - Exploration: methods/exploration.md
      - Ablations: methods/ablations.md
      - Tabular Q-learning: methods/tabular.md
  - Presets: presets.md
  - Running experiments: running.md
  - Comparing methods across seeds: comparing.md
  - Your own environment: own-env.md
  - Seeds, sweeps and hosts: scaling.md
  - Checkpoints and resume: checkpoints.md
  - Command line: cli.md
  - Debugging DQN: debugging.md
  - Performance: performance.md
  - How to add a method: adding-a-method.md
  - The library's pieces: library.md
  - Benchmarks:
      - benchmarks/RESULTS.md
      - C51 and Rainbow: benchmarks/rainbow.md
      - MinAtar, Rainbow against DQN: benchmarks/minatar.md
      - The CartPole study: benchmarks/study_cartpole.md
  - API reference:
      - api/index.md
      - Runs: api/runs.md
      - Configuration: api/config.md
      - Agent and learners: api/agent.md
      - Networks: api/networks.md
      - TD kernels: api/targets.md
      - Replay: api/replay.md
      - Actors and policies: api/actors.md
      - The core: api/core.md
      - Tabular: api/tabular.md
      - Host layer: api/host.md
