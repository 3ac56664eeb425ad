site_name: gridtick
site_description: Cyclic tasks in asyncio/uvloop, phase-locked to an absolute CLOCK_MONOTONIC grid, with honest per-task timing telemetry.
docs_dir: docs
site_dir: site
strict: true

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Concepts: concepts.md
  - How-to:
      - Embed in an asyncio service: howto/service.md
      - Changing tasks while the service runs: howto/live-tasks.md
      - "Under load: shared loop, thread or process": howto/under-load.md
      - A robot loop with barrier groups: howto/robot-loop.md
      - Faults, overruns and shutdown: howto/faults.md
      - Structured logs and audit: howto/audit.md
      - Metrics with Prometheus and OpenTelemetry: howto/metrics.md
      - Real-time tuning: howto/realtime.md
      - "Many processes, many hosts": howto/fleet.md
      - "Replicas: one run per slot across processes": howto/replicas.md
      - Testing with virtual time: howto/testing.md
  - Command line: cli.md
  - API reference: api.md
  - Benchmarks: benchmarks.md
  - Architecture (contributors): architecture.md
  - Changelog: changelog.md

theme:
  name: material
  features:
    - content.code.copy
    - navigation.sections
    - navigation.top
    - toc.follow
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

markdown_extensions:
  - admonition
  - attr_list
  - def_list
  - footnotes
  - tables
  - toc:
      permalink: true
  - pymdownx.details
  - pymdownx.highlight:
      anchor_linenums: true
  - pymdownx.inlinehilite
  - pymdownx.snippets:
      base_path: [!relative $config_dir]
      check_paths: true
  - pymdownx.superfences:
      custom_fences:
        - name: mermaid
          class: mermaid
          format: !!python/name:pymdownx.superfences.fence_code_format

plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_root_heading: true
            show_root_full_path: true
            show_source: false
            members_order: source
            separate_signature: true
            show_signature_annotations: true
            signature_crossrefs: true
            merge_init_into_class: true
            show_if_no_docstring: true
            filters: ["!^_"]
            heading_level: 2
