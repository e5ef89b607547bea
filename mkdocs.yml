# The documentation site: `pip install -e '.[docs]' && mkdocs serve` (http://127.0.0.1:8000),
# `mkdocs build --strict` in .ci/run. Every page under docs/ must be in the nav below
# (tests/test_docs.py checks it, and --strict fails on an omitted page or a broken link; plain
# `mkdocs serve` only warns, so that a page being written can be looked at).
site_name: cablebot
site_description: Winch controller for large sagging-cable robots, and the emulated drives and plant to test it against
docs_dir: docs
site_dir: site

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - toc.follow
    - search.highlight
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

plugins:
  - search

# mkdocs 1.6: with --strict every warning fails the build, so each of these fails it too.
validation:
  nav:
    omitted_files: warn
    not_found: warn
    absolute_links: warn
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - How the controller works:
      - The cycle and the models: how-it-works.md
      - Estimator, payload and damping: estimator.md
      - Safety supervision: safety.md
      - "After a cable break: the post-fault recording and the recovery": cable-break.md
      - "After a cable break: the remaining cables' workspace": remaining-workspace.md
  - The command line: cli.md
  - "The service: serve and ctl": service.md
  - The plant and scenarios: plant.md
  - "The ropes' own modes": rope-modes.md
  - Reports:
      - The verdict and the sections: reports.md
      - Reading a run's figures: reading-reports.md
  - Looking at the robot in Foxglove: foxglove.md
  - The vcan HIL suite: hil.md
  - Deployment on the winch controller PC:
      - The winch controller PC: deployment.md
      - The robot description for real drives: real-drives.md
  - Measured figures: figures.md
  - "The sweep with oracles": sweep-oracles.md
  - Development: development.md
