# The API reference site: `make docs` (mkdocs build --strict into build/site). Pages under
# docs/api render the docstrings (mkdocstrings, Google style); docs/_hooks.py adds the
# README's API tour and the example notebooks as pages at build time; docs/_griffe_doctests.py
# renders the docstrings' doctest examples as code.
site_name: jilmpc
site_description: Iterative learning model predictive control (ILMPC) in JAX — API reference
docs_dir: docs
site_dir: build/site
use_directory_urls: false
strict: true
exclude_docs: |
  _hooks.py
  _griffe_doctests.py
hooks:
  - docs/_hooks.py

theme:
  name: material
  font: false          # no web fonts: the site works offline
  features:
    - navigation.sections
    - navigation.top
    - search.highlight
    - content.code.copy

plugins:
  - search:
      # split words on white space and punctuation but keep dotted numbers whole, so that
      # a thesis equation number such as 2.55 or 4.31 is one search term
      separator: '[\s\-,:;!=\[\]()"/]+|\.(?!\d)'
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [.]
          options:
            extensions:
              - docs/_griffe_doctests.py:FenceDoctests
            docstring_style: google
            docstring_options:
              warn_unknown_params: false
              warn_missing_types: false
            show_submodules: false
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            show_signature_annotations: false
            separate_signature: true
            members_order: source
            merge_init_into_class: true
            filters: ["!^_"]
            heading_level: 2

markdown_extensions:
  - admonition
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences

validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn

nav:
  - Home: index.md
  - API tour: tour.md
  - Notebooks:
      - Quick start: notebooks/quickstart.md
      - Your own plant: notebooks/own_plant.md
  - API reference:
      - Systems: api/systems.md
      - Lifted matrices: api/lifted.md
      - Estimation: api/estimation.md
      - Identification: api/identification.md
      - QP solver: api/qp.md
      - Controllers: api/controllers.md
      - Plants: api/plants.md
      - Closed loop, sweeps, tuning: api/simulate.md
      - Analysis: api/analysis.md
      - Plotting: api/plotting.md
      - Command line and experiments: api/cli.md
