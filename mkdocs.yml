site_name: gpfactors
site_description: Nonparametric probabilistic models as GTSAM factors
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
hooks:
  - docs/hooks.py
# `mkdocs serve` rebuilds when these change too (the site shows them)
watch:
  - gpfactors
  - README.md
  - BENCHMARKS.md
  - notebooks
exclude_docs: |
  hooks.py
  docstrings.py
validation:
  nav:
    omitted_files: warn
    not_found: warn
  links:
    not_found: warn
    anchors: warn
plugins:
  - search
  - mkdocs-jupyter:
      include: ["*.ipynb"]
      execute: false
      cache: false
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: auto
            docstring_options:
              style_order: [numpy, google]
              default: numpy
              per_style_options:
                google:
                  warn_missing_types: false
                numpy:
                  warn_missing_types: false
            extensions:
              - docs/docstrings.py:SphinxMarkup
            show_root_heading: true
            # no private names; of the special methods, those a user calls
            filters: ["!^_", "^__(call|add|len|iter|getitem|enter|exit)__$"]
            show_submodules: false
            show_if_no_docstring: true
            show_source: false
            merge_init_into_class: true
            separate_signature: true
            show_signature_annotations: true
            summary: true
markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true
      inline_syntax: [round]
  - toc:
      permalink: true
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
nav:
  - Home: README.md
  - Installation: installation.md
  - Notebooks:
      - notebooks/01_gp_factors.ipynb
      - notebooks/02_cloth_simulation.ipynb
      - notebooks/03_nbp.ipynb
      - notebooks/04_cgpdm_cloth.ipynb
      - notebooks/05_mocgpdm.ipynb
      - notebooks/06_dynamic_imitation.ipynb
      - notebooks/07_torch_factors.ipynb
      - notebooks/08_cloth_mpc.ipynb
      - notebooks/09_range_only_slam.ipynb
  - Benchmarks: BENCHMARKS.md
  - API reference:
      - api/index.md
      - gpfactors.datasets: api/gpfactors.datasets.md
      - gpfactors.errors: api/gpfactors.errors.md
      - gpfactors.executors: api/gpfactors.executors.md
      - gpfactors.factors: api/gpfactors.factors.md
      - gpfactors.inference: api/gpfactors.inference.md
      - gpfactors.models.gp: api/gpfactors.models.gp.md
      - gpfactors.models.cloth: api/gpfactors.models.cloth.md
      - gpfactors.models.imitation: api/gpfactors.models.imitation.md
      - gpfactors.sim: api/gpfactors.sim.md
      - gpfactors.control: api/gpfactors.control.md
