# The documentation site: `make docs` builds it with --strict (CI), `mkdocs serve` serves it locally.
# Pages live under docs/; docs/results is a link to benchmarks/results, so each result's README.md is
# the page of its folder. A page under docs/ that the nav below does not list is added under "More"
# by docs/hooks.py, so a new page needs no edit here; list it below to give it a place of its own.
site_name: ESPADA pipeline
docs_dir: docs
strict: true
theme:
  name: mkdocs
exclude_docs: |
  *.py
  /results/policy_matrix*/cells/
hooks:
  - docs/hooks.py
validation:
  nav:
    omitted_files: info
    not_found: warn
  links:
    not_found: warn
    anchors: warn
    unrecognized_links: warn

nav:
  - Home: index.md
  - Design:
      - design/stage-contract.md
      - design/caching.md
      - design/parameters.md
      - design/bad-input.md
      - design/structure.md
  - Stages:
      - stages/sample.md
      - stages/datasets.md
      - stages/relations.md
      - stages/perception.md
      - stages/propagation.md
      - stages/compile.md
  - Guides:
      - guides/label-studio.md
      - guides/prefect.md
      - guides/dvc.md
      - guides/evaluation.md
  - Results:
      - project/results.md
      - results/policy_matrix/README.md
      - results/policy_matrix_6k/README.md
      - results/policy_cost/README.md
      - results/policy_transfer_cube_cpu/README.md
      - results/sim_propagation/README.md
      - results/g1_propagation/README.md
      - results/dtw/README.md
      - results/compile_video/README.md
      - results/reader/README.md
      - results/sample/README.md
      - results/scale/README.md
      - results/noop_run/README.md
      - results/teammate/README.md
      - results/studio/README.md
      - results/opencv/README.md
  - Project:
      - project/testing.md
      - project/verified.md
