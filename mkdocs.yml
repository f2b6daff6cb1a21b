# The documentation site: `python3 -m pip install -e ".[docs]" && mkdocs build --strict` (site/),
# or `mkdocs serve`. .ci/run builds it with --strict.
site_name: gleam
site_description: Collaborative, real-time light estimation for mixed reality
docs_dir: docs
site_dir: site
strict: true
# The readthedocs theme bundles its fonts, CSS and JavaScript; highlight.js would come from a CDN, so
# it is off (mkdocs_hooks.py fails the build on any page that loads from another host).
theme:
  name: readthedocs
  highlightjs: false
  navigation_depth: 3
extra_css:
  - css/extra.css
markdown_extensions:
  - toc:
      permalink: true
  - tables
  - fenced_code
  - admonition
hooks:
  - mkdocs_hooks.py
# Pages built from files outside docs/ (mkdocs_hooks.INCLUDED_PAGES); `mkdocs serve` rebuilds on them.
watch:
  - protocol/PROTOCOL.md
  - bench/RESULTS.md
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
nav:
  - Home: index.md
  - The demo: demo.md
  - A photo of a ball: photo.md
  - A room of devices: deploy.md
  - Target and intrinsics files: targets.md
  - HDR and brackets: hdr.md
  - Outputs and renderers: outputs.md
  - Policies: policies.md
  - Protocol: protocol.md
  - Reliability: reliability.md
  - Known limits: limits.md
  - Results: results.md
  - Benchmark tables: bench-results.md
  - Development: development.md
  - Metrics: metrics.md
  - Single-board computer: sbc.md
