# The documentation site: `make docs` (or `mkdocs build --strict`, which the tests run). Every page is plain
# Markdown under docs/ and reads on GitHub too; its generated blocks (tables the commands write, and the
# environment's tables generated from the code) are filled by docs/_scripts/hooks.py at build time.
site_name: WMRTrack
site_description: A Gymnasium benchmark of RL against the ADRC+MPC tracking controller of a wheeled mobile robot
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
  palette:
    - scheme: default
      toggle: {icon: material/brightness-7, name: Dark mode}
    - scheme: slate
      toggle: {icon: material/brightness-4, name: Light mode}

hooks:
  - docs/_scripts/hooks.py

# The files the commands write are included into the pages (docs/_scripts/blocks.py), not pages of their own.
exclude_docs: |
  _scripts/
  figures/**/*.md
  paper/*.md
  tables/

validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

markdown_extensions:
  - admonition
  - attr_list
  - md_in_html
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            show_root_full_path: true
            members_order: source
            heading_level: 3
            show_signature_annotations: false
            separate_signature: true

nav:
  - Home: index.md
  - Installation: installation.md
  - Environment: environment.md
  - Symbolic model: symbolic.md
  - Notes on the paper: paper-notes.md
  - Baseline: baseline.md
  - Results: results.md
  - Robustness: robustness.md
  - Hard conditions: hard-conditions.md
  - "Hard conditions: what did not ship": hard-conditions-attempts.md
  - Agents: agents.md
  - Distillation: distillation.md
  - Scale-out: scale-out.md
  - Speed: speed.md
  - Design notes: design-notes.md
  - API reference: api.md
