site_name: bopbench
site_description: Dataflow benchmarking harness for the BOP 6D object pose benchmark
docs_dir: docs
site_dir: build/site
use_directory_urls: false
theme:
  name: material
  font: false   # system fonts: the site fetches nothing from the network
  features:
    - navigation.sections
    - content.code.copy
  palette:
    scheme: default
exclude_docs: |
  _hooks/
hooks:
  - docs/_hooks/generated.py
markdown_extensions:
  - admonition
  - tables
  - toc:
      permalink: true
  - pymdownx.arithmatex:
      generic: true
  - pymdownx.superfences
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
  - Using it:
      - Datasets and layouts: datasets.md
      - Segmenters and detection files: segmenters.md
      - Configuration and presets: configuration.md
      - Evaluation: evaluation.md
      - Comparisons and uncertainty: comparisons.md
      - The leaderboard row: leaderboard.md
      - Reports and MLflow: tracking.md
      - Clusters and GPUs: clusters.md
      - GPU and CPU workers: scaling.md
      - The cache: cache.md
      - Troubleshooting: troubleshooting.md
  - The method:
      - FreeZeV2 stage by stage: method.md
      - Deviations from the paper: deviations.md
      - Segmentation evaluation: segmentation.md
  - Engineering:
      - Benchmarks: benchmarks.md
      - Reproducibility: reproducibility.md
      - Testing: testing.md
      - Module contracts: CONTRACTS.md
      - "Failures on lmo-semireal": lmo-semireal-failures.md
  - Command line reference: reference/cli.md
