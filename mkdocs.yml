site_name: rigsim
site_description: Simulator of an electro-mechanical flight-control actuator test rig for force-fight compensation design
repo_name: rigsim
docs_dir: docs
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/hooks.py

exclude_docs: |
  hooks.py
  bench/

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/hooks.py:SphinxRoles
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            filters: ["!^_"]
            show_if_no_docstring: false
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - User guide:
      - Scenarios: guide/scenarios.md
      - The model and its parameters: guide/model.md
      - Controllers and writing your own: guide/controllers.md
      - Logs and viewers: guide/logs.md
      - Sweeps and clusters: guide/sweeps.md
      - FMU co-simulation: guide/fmu.md
      - Comparison with measured data: guide/compare.md
      - Ground truth and linear models: guide/truth_linear.md
      - Force-fight feedback: guide/feedback.md
      - GRNN feedforward: guide/grnn.md
      - Faults, monitors and redundancy: guide/faults.md
  - How a physics step flows: physics_step.md
  - Layout: layout.md
  - Performance: performance.md
  - Testing: testing.md
  - Reference:
      - Command line: reference/cli.md
      - Reference results: reference/results.md
      - Parameters: reference/parameters.md
      - Library API: reference/api.md
      - Simulation: reference/simulation.md
      - Model: reference/model.md
      - Blocks and engine: reference/engine.md
      - Outputs: reference/outputs.md
      - Apps: reference/apps.md
      - Controllers: reference/controllers.md
