# The documentation site: `make docs` builds it strictly into site/ (git-ignored), `make docs-serve` serves
# it on 127.0.0.1. Nothing is fetched at build or view time: no plugin that downloads, no web fonts.
# docs/reference/ is generated from the code (`workbench docs reference`); edit the code, not those pages.
site_name: HEV energy-management workbench
site_description: Transfer deep reinforcement learning (PPO) energy management of a power-split hybrid, with DP and ECMS baselines
docs_dir: docs
site_dir: site
use_directory_urls: true

theme:
  name: material
  font: false
  language: en
  features:
    - navigation.sections
    - navigation.top
    - navigation.footer
    - navigation.indexes
    - toc.follow
    - search.highlight
    - content.code.copy
  palette:
    - media: "(prefers-color-scheme: light)"
      scheme: default
      toggle:
        icon: material/weather-night
        name: Dark mode
    - media: "(prefers-color-scheme: dark)"
      scheme: slate
      toggle:
        icon: material/weather-sunny
        name: Light mode

plugins:
  - search

markdown_extensions:
  - tables
  - admonition
  - attr_list
  - md_in_html
  - def_list
  - footnotes
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.superfences
  - pymdownx.highlight
  - pymdownx.inlinehilite

validation:
  links:
    anchors: warn

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Guides:
      - guides/data.md
      - guides/vehicle-and-env.md
      - guides/vehicles.md
      - guides/baselines.md
      - guides/agents-and-transfer.md
      - guides/dp-cloning.md
      - guides/fine-tuning.md
      - guides/controller.md
      - guides/studies.md
      - guides/leaderboard.md
      - guides/tracking.md
      - guides/dashboards.md
      - guides/several-machines.md
  - Where this differs from the paper: differences.md
  - Results:
      - results/index.md
      - results/leaderboard-paper.md
      - results/leaderboard-quick.md
      - results/study-clone_transfer-paper.md
      - results/study-cross_vehicle-paper.md
      - results/study-cross_vehicle_clone-paper.md
      - results/vehicles.md
  - Reference:
      - reference/cli.md
      - reference/config.md
      - reference/tags.md
      - reference/make.md
      - reference/env.md
  - Evidence:
      - evidence/index.md
      - evidence/ppo-tuning.md
      - evidence/dp-cloning-screens.md
      - evidence/paper-studies.md
      - evidence/paper-board.md
      - evidence/charge-sustaining.md
      - evidence/performance.md
      - evidence/leaderboard-runtime.md
      - evidence/guided-fine-tuning.md
      - evidence/controller-latency.md
      - evidence/offpolicy-groups.md
      - evidence/service-faults.md
  - Contributing: contributing.md
  - Changelog: changelog.md
