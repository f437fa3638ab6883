# The documentation site: `make docs` (mkdocs build --strict). docs/gen_reference.py adds the generated
# command-line and configuration references at build time.
site_name: rollover-hil-rig
site_description: Hardware-in-the-loop rig for rollover-prevention research on a reduced-scale instrumented car
copyright: Copyright (c) 2026 The rollover-hil-rig authors, MIT License
docs_dir: docs
site_dir: build/site
strict: true

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight

hooks:
  - docs/gen_reference.py

exclude_docs: |
  gen_reference.py

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.details

nav:
  - Home: index.md
  - Quickstart: quickstart.md
  - Field guide: field-guide.md
  - Using the rig:
      - Simulation: simulation.md
      - Controllers: controllers.md
      - Writing your own controller: writing-controllers.md
      - SIL and robustness studies: studies.md
      - The HIL loop: hil-loop.md
      - Validation and identification: validation.md
  - The car:
      - The car file: car-file.md
      - Bring-up and arming: bring-up.md
      - CAN contract and firmware: firmware.md
      - Safety case: safety.md
  - The model: model.md
  - Reference:
      - Command line: reference/cli.md
      - Command-line conventions: reference/conventions.md
      - Configuration: reference/config.md
      - Run format: run-format.md
  - Benchmarks: benchmarks.md
  - Development: development.md
