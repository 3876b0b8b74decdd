site_name: pimpcs
site_description: Physics-informed neural surrogates of an MPC (PI-MPCS)
docs_dir: docs
site_dir: site
strict: true
theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
    - search.highlight
nav:
  - Getting started: index.md
  - The pipeline: pipeline.md
  - Systems: systems.md
  - Experiments: experiments.md
  - Offset-free and delay-aware experts: experts.md
  - The MLflow UI: ui.md
  - What the losses do: losses.md
  - Results: results.md
  - "Results: the loss and expert studies": results_studies.md
  - "Results: the peers": results_peers.md
  - "Results: verification": results_verification.md
  - "Results: speed figures": results_performance.md
  - Results archive: results_archive.md
  - Side by side with the peers: peers.md
  - Performance: performance.md
  - Verification: verification.md
  - Configuration reference: configuration.md
  - Your data is safe: your-data.md
  - Python API: api.md
  - Development: development.md
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.superfences
  - pymdownx.highlight
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: sphinx
            show_source: false
            show_root_heading: true
            heading_level: 2
            members_order: source
            filters: ["!^_"]
validation:
  links:
    anchors: warn
