# The documentation site: `make docs` builds it into site/ (mkdocs build --strict: a warning is an error).
site_name: kcbf
site_description: Control barrier functions from learned Koopman operators
docs_dir: docs
site_dir: site
strict: true
hooks:
  - docs/hooks.py   # README.md -> guide.md
exclude_docs: |
  *.py

theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy

markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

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
              returns_multiple_items: false   # a Returns section is one description; its type: the annotation
            docstring_section_style: table
            members_order: source
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_submodules: false
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_[^_]", "!^__(?!call__$)"]   # public names and __call__
            heading_level: 2

nav:
  - Home: index.md
  - User's guide: guide.md
  - Results:
      - The certificate: certificate.md
      - Obstacle scenarios: scenarios.md
      - Multi-agent swaps: multi_agent.md
      - Quadrotors landing: landing.md
      - Learned dictionaries: learned_dictionaries.md
      - Speed: benchmarks.md
      - Reference data: reference_data.md
  - API reference:
      - Overview: api/index.md
      - kcbf.systems: api/systems.md
      - kcbf.backup: api/backup.md
      - kcbf.legacy: api/legacy.md
      - kcbf.data: api/data.md
      - kcbf.dictionaries: api/dictionaries.md
      - kcbf.koopman: api/koopman.md
      - kcbf.bounds: api/bounds.md
      - kcbf.safety: api/safety.md
      - kcbf.sim: api/sim.md
      - kcbf.eval: api/eval.md
      - kcbf.pipeline: api/pipeline.md
      - kcbf.export: api/export.md
