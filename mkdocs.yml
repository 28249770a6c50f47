# Documentation site: `pip install -e ".[docs]" && mkdocs build --strict` (or `mkdocs serve`).
site_name: safe-coverage
site_description: >-
  Safe multi-agent RL for multi-UAV dynamic coverage on TorchRL, with a reusable
  discrete-time CBF shield and swappable batched QP backends.
repo_name: safe-coverage
docs_dir: docs
site_dir: site
strict: true
exclude_docs: |
  gen_cli_reference.py
# raw result tables (linked from the results page, not pages of their own)
not_in_nav: |
  results_data/**/*.md

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow
  palette:
    - scheme: default
      primary: indigo

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - The coverage task: coverage.md
  - The shield: shield.md
  - QP backends: backends.md
  - Hand-made controllers: controllers.md
  - Training: training.md
  - Training on a cluster: cluster.md
  - Results: results.md
  - Deployment: deployment.md
  - Complexity: complexity.md
  - Testing: testing.md
  - Tutorials:
      - tutorials/index.md
      - Quickstart: tutorials/quickstart.md
      - The shield on the coverage env: tutorials/shield_on_env.md
      - A custom constraint: tutorials/custom_constraint.md
      - The shield on VMAS navigation: tutorials/vmas_navigation_shield.md
      - Comparing QP backends: tutorials/compare_backends.md
      - Train and evaluate: tutorials/train_and_evaluate.md
  - API reference:
      - api/index.md
      - Environments: api/envs.md
      - Shield: api/shield.md
      - Constraint builders: api/constraints.md
      - QP backends: api/backends.md
      - Policies: api/policies.md
      - Evaluation: api/evaluation.md
      - Training: api/training.md
      - Algorithms: api/algorithms.md
      - Deployment: api/deploy.md
      - Command line: api/cli.md

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.inlinehilite
  - pymdownx.superfences
  - pymdownx.snippets:
      # tutorials include the example scripts verbatim: --8<-- "examples/NAME.py"
      base_path: ["."]
      check_paths: true

# MathJax 3.2.2 (npm package mathjax, Apache-2.0), bundled: formulas render offline
extra_javascript:
  - javascripts/mathjax.js
  - javascripts/mathjax/tex-svg.js

plugins:
  - search
  - autorefs
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: ["."]
          options:
            docstring_style: google
            docstring_options:
              # backends document their **settings under "Keyword Args", and some
              # parameters are documented in groups ("position_key / velocity_key")
              warn_unknown_params: false
              warn_missing_types: false
            docstring_section_style: table
            show_source: false
            show_root_heading: true
            show_root_full_path: false
            show_symbol_type_heading: true
            members_order: source
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: false
            filters: ["!^_"]
            heading_level: 2

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: info
    unrecognized_links: warn
