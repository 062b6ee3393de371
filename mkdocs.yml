site_name: pcstream
site_description: Out-of-core denoising, smoothing and upsampling of large point clouds
docs_dir: docs
site_dir: site
theme:
  name: readthedocs
strict: true
hooks:
  - docs/hooks/cli_reference.py
markdown_extensions:
  - tables
  - toc:
      permalink: true
exclude_docs: |
  hooks/
nav:
  - Overview: index.md
  - Command line: cli.md
  - Python API: api.md
  - Formats: formats.md
  - Interoperability: interop.md
  - How a run goes: engine.md
  - Writing a stage: stages.md
  - Evaluation: evaluation.md
  - Training PU-Net: training.md
  - Dask clusters: cluster.md
  - Benchmarks: benchmarks.md
# every broken link, missing anchor or page left out of the nav is a warning, which
# `mkdocs build --strict` turns into a failure
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
