site_name: ngpkit
site_description: NeRF and Instant-NGP in PyTorch, on a laptop CPU or a CUDA GPU
docs_dir: docs
strict: true
theme:
  name: material
  features: [navigation.sections, content.code.copy]
markdown_extensions:
  - tables
  - admonition
  - toc:
      permalink: true
  - pymdownx.superfences
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            show_source: false
            docstring_style: google
            show_root_heading: true
            members_order: source
            show_if_no_docstring: false
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - Guides:
      - Scenes: scenes.md
      - Training: training.md
      - Evaluation: evaluation.md
      - Rendering and export: rendering.md
      - The live viewer: viewer.md
      - Large captures: large-captures.md
      - Distributed training: distributed.md
      - Reliability: reliability.md
      - Your own photos (ngp process): process.md
      - One command from a capture (ngp capture): capture.md
  - Reference:
      - Command line: cli.md
      - Python API: api.md
  - Design:
      - The design: design.md
      - Instant-NGP parity: ngp-parity.md
  - Measurements:
      - The papers' claims on a CPU: paper-claims.md
      - Measured figures: figures.md
      - Behind the defaults: measurements.md
