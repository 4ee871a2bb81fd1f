site_name: jaxsusp
site_description: A differentiable batch simulator for vehicle active suspension, in JAX
repo_name: jaxsusp
docs_dir: docs
strict: true
exclude_docs: |
  /_hooks/

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

hooks:
  - docs/_hooks/included.py

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - toc.follow
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true

extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            docstring_options:
              warn_missing_types: false
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - User guide:
      - The model: model.md
      - Roads: roads.md
      - Controllers: controllers.md
      - Your own controller: your-controller.md
      - Metrics: metrics.md
      - Sweeps: sweeps.md
      - Tuning: tuning.md
  - Findings: findings.md
  - Performance: performance.md
  - Architecture: architecture.md
  - Adding a car feature: car-features.md
  - API reference:
      - Simulation: api/simulate.md
      - Vehicle and model: api/model.md
      - Roads: api/road.md
      - Metrics: api/metrics.md
      - Tables: api/tables.md
      - Controllers: api/controllers.md
      - Jobs: api/jobs.md
