# `make docs` builds this site into site/ (mkdocs build --strict: a broken link or a missing
# docstring target fails the build, and `make test` runs it).
site_name: MoIRA
site_description: Zero-shot text routing over a pool of specialist robot policies.
docs_dir: docs
site_dir: site
strict: true
theme:
  name: mkdocs
  navigation_depth: 3
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
validation:
  links:
    not_found: warn
    anchors: warn
    absolute_links: warn
    unrecognized_links: warn
plugins:
  - search
  - mkdocstrings:
      default_handler: python
      handlers:
        python:
          paths: [src]
          options:
            docstring_style: google
            show_source: false
            show_root_heading: true
            show_signature_annotations: true
            separate_signature: true
            members_order: source
            filters: ["!^_"]
            merge_init_into_class: true
nav:
  - Home: index.md
  - Guides:
      - Your own pool: pools.md
      - Serving robots: serving.md
      - Ray Serve: ray.md
      - Command line: cli.md
      - Python: python.md
      - Built-in pools: builtin-pools.md
      - Architecture: architecture.md
      - LeRobot experts: lerobot.md
      - Development and tests: development.md
  - Results:
      - Overview: results/index.md
      - "Routing: out-of-scope requests": results/routing-abstention.md
      - "Routing: quality and unseen tasks": results/routing.md
      - "Routing: spoken, mistyped and terse instructions": results/routing-robust.md
      - "Routing: prompt-router ablation": results/lm-ablation.md
      - "Routing: latency and start-up": results/routing-latency.md
      - "CLI start-up without torch": results/cli-startup.md
      - "Meta-World closed loop": results/metaworld.md
      - "Meta-World report (generated)": metaworld/report.md
      - "Meta-World protocol": metaworld/PROTOCOL.md
      - "Lifelong skills": results/lifelong.md
      - "Lifelong report (generated)": lifelong/report.md
      - Serving regimes: results/serving.md
      - Policy server: results/server.md
      - Ray Serve: results/ray.md
      - "Routing table (generated)": results/routing-table.md
  - API reference:
      - Pools: api/experts.md
      - Routers: api/routers.md
      - Encoders: api/encoders.md
      - Tasks: api/tasks.md
      - Engine and serving: api/engine.md
      - Server and Ray Serve: api/server.md
      - Client: api/client.md
      - Records and errors: api/types.md
