# The documentation site: `mkdocs build --strict` (tests/test_docs.py builds it so in CI),
# `mkdocs serve` to read it while writing.
site_name: lkfmu
site_description: >-
  The lane-keeping and collision-avoidance controller of Fahmy et al. as a library, FMI
  co-simulation FMUs and a CAN-in-the-loop harness
docs_dir: docs

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - content.code.copy
    - search.highlight
  palette:
    - scheme: default
      primary: indigo

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight
  - pymdownx.snippets:
      base_path: ["."]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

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
            show_source: false
            show_if_no_docstring: true
            show_attribute_values: false
            separate_signature: true
            show_signature_annotations: true
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            filters: ["!^_"]
            heading_level: 2

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Scenarios and the verdict: scenarios.md
  - The model and the paper: model.md
  - Controllers:
      - Algorithm 1 and the NMPC: controllers.md
      - When the MPC cannot pass: mpc-safety.md
  - FMI users:
      - FMUs and system files: fmi.md
      - Hosts and foreign FMUs: fmi-hosts.md
  - HIL users:
      - Bus, nodes and replay: hil.md
      - The bus contract: bus.md
      - Plant, sensors and actuators: robustness.md
  - Reviewers:
      - Recordings and figures: reviewers.md
      - The recording: recordings.md
  - Sweeps and clusters: sweeps.md
  - Performance:
      - The figures and how they are measured: performance.md
      - NMPC step time: performance-mpc.md
      - Runs around the controller: performance-runs.md
      - The test suite: performance-tests.md
  - Reliability and security:
      - What is checked: security.md
      - Edge cases: reliability.md
  - Command line: cli.md
  - API reference:
      - Library: api/library.md
      - Control: api/control.md
      - FMUs: api/fmu.md
      - Harness: api/harness.md
