# The documentation site: `make docs` builds it into site/; `make check` builds it strictly (a broken link or a page
# left out of the nav fails), so the docs cannot rot unnoticed.
site_name: croptrail
site_description: agricultural robot recordings -> spatial-temporal training data (Smitt et al., IROS 2022)
docs_dir: docs
site_dir: site
strict: true
nav:
  - Home: index.md
  - The pipeline: pipeline.md
  - Command options: options.md
  - When registration helps: registration.md
  - The data contract: data-contract.md
  - Scaling out: scaling.md
  - Measured figures: measured.md
  - Results: results.md
  - Code layout: architecture.md
validation:
  omitted_files: info
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
exclude_docs: |
  results/
