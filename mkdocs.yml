site_name: pyg-gorela
site_description: Viewpoint-invariant heterogeneous GNNs (GoRela) on PyTorch Geometric
repo_name: pyg-gorela
theme:
  name: material
  features:
    - content.code.copy
markdown_extensions:
  - admonition
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
  - tables
# MathJax renders the arithmatex output in the browser; building needs no network.
extra_javascript:
  - javascripts/mathjax.js
  - https://cdn.jsdelivr.net/npm/mathjax@3/es5/tex-mml-chtml.js
# the docstring extension is build code, not a page
exclude_docs: |
  /_ext/
plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            # PyG's style: Google sections with reST markup inside, which
            # docs/_ext/rst_markup.py turns into Markdown (math, cross-references).
            docstring_style: google
            extensions:
              - docs/_ext/rst_markup.py:RstMarkup
            show_source: false
            show_root_heading: true
            heading_level: 3
            merge_init_into_class: true
nav:
  - Home: index.md
  - Getting started: getting_started.md
  - Layers: layers.md
  - Data and graph schema: data.md
  - Model, baselines, ablations: model.md
  - HighwaySim: highway_sim.md
  - Metrics and losses: metrics.md
  - Deploy: deploy.md
  - Experiments:
      - Overview: experiments.md
      - Model comparison: experiments/compare_models.md
      - Viewpoint sensitivity: experiments/viewpoint_sensitivity.md
      - Sample efficiency: experiments/sample_efficiency.md
      - Qualitative results: experiments/qualitative.md
      - Runtime scaling: experiments/runtime_scaling.md
      - Sim to real (CommonRoad): experiments/sim_to_real.md
  - Benchmarks: benchmarks.md
  - API reference:
      - pyg_gorela.nn: api/nn.md
      - pyg_gorela.models: api/models.md
      - pyg_gorela.geometry: api/geometry.md
      - pyg_gorela.training: api/training.md
